"""Helpers of the tests and the benchmarks, in one place: `tempserver` (a real PostgreSQL server
in a temporary folder), `harness` (a real `psnlab serve` process, bot studies, headless
chromium) and `probe` (a headless viser client and an ASGI app served in a thread). The
platform's own code never imports them (`psnlab simulate` aside, which starts its server with
`harness`); docs/architecture.md places the package above study and below bench."""
