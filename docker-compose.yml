# PostgreSQL, several app hosts and nginx in front, for labs that outgrow one machine
# (docs/scaling.md):   docker compose up --build --scale app=3
# Participants and staff use http://localhost:8000 (the proxy). No Docker engine runs on the
# development machines: tests/unit/test_compose.py checks this file, and `psnlab bench
# cluster` runs the same nginx configuration with app hosts on loopback ports.
name: psnlab
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: psnlab
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-psnlab}
      POSTGRES_DB: psnlab
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U psnlab -d psnlab"]
      interval: 5s
      timeout: 3s
      retries: 20
  # Migrations (and the demo study, with a one-time admin password in its log) run once,
  # before any app host starts: `docker compose logs migrate`.
  migrate:
    build: .
    command: ["psnlab", "db", "upgrade", "--demo"]
    environment:
      DATABASE_URL: postgresql+psycopg://psnlab:${POSTGRES_PASSWORD:-psnlab}@db:5432/psnlab
      PSNLAB_PUBLIC_URL: ${PSNLAB_PUBLIC_URL:-http://localhost:8000}
    depends_on:
      db:
        condition: service_healthy
  # App hosts: scale freely. Each is named by its container's host name and port
  # (PSNLAB_HOST_NAME), holds a lease in the database and runs its participants' workers.
  app:
    build: .
    command: ["psnlab", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      DATABASE_URL: postgresql+psycopg://psnlab:${POSTGRES_PASSWORD:-psnlab}@db:5432/psnlab
      PSNLAB_PUBLIC_URL: ${PSNLAB_PUBLIC_URL:-http://localhost:8000}
      PSNLAB_TRUSTED_PROXIES: 10.0.0.0/8,172.16.0.0/12,192.168.0.0/16
    expose:
      - "8000"
    restart: unless-stopped
    depends_on:
      migrate:
        condition: service_completed_successfully
  # nginx routes each participant to one app host (consistent hash of their link code) and
  # falls through to another when it is down; the image fills in the template's ${...}.
  proxy:
    image: nginx:1.27
    environment:
      PSNLAB_LISTEN: "8080"
      PSNLAB_UPSTREAMS: /etc/nginx/psnlab/upstreams.conf
    volumes:
      - ./deploy/nginx/psnlab.conf.template:/etc/nginx/templates/psnlab.conf.template:ro
      - ./deploy/nginx/upstreams.compose.conf:/etc/nginx/psnlab/upstreams.conf:ro
    ports:
      - "127.0.0.1:8000:8080"
    depends_on:
      app:
        condition: service_started
volumes:
  pgdata: {}
