"""HTTP and WebSocket routers. Thin: they validate, call the study engine, and answer."""
