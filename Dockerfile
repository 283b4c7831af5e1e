# The app image for docker-compose.yml. torch is pinned to the CPU build.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY server ./server
COPY analysis ./analysis
COPY web ./web
COPY study_protocols ./study_protocols
COPY migrations ./migrations
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -e .
# numba's cache of the workers' kernels, compiled into the image (see the Makefile's venv)
RUN python -c "import server.study.preload"
EXPOSE 8000
