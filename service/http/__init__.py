"""HTTP: the FastAPI app, its dependencies, middleware, routes, the page and the server."""
