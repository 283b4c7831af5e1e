"""Benchmarks: `psnlab bench NAME` runs `server/bench/NAME.py:main(json_out)`."""
