"""Storage: ORM models, engine and sessions, the batched sample writer, repositories."""
