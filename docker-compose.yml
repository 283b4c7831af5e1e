# PostgreSQL and the app, for labs that outgrow one machine (see README: "PostgreSQL").
# No Docker engine runs on the development machines: tests/unit/test_compose.py checks this file.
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
  app:
    build: .
    command: ["psnlab", "serve", "--demo", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      DATABASE_URL: postgresql+psycopg://psnlab:${POSTGRES_PASSWORD:-psnlab}@db:5432/psnlab
      PSNLAB_PUBLIC_URL: ${PSNLAB_PUBLIC_URL:-http://localhost:8000}
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      db:
        condition: service_healthy
volumes:
  pgdata: {}
