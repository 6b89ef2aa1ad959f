"""The HTTP routers: /v1 depth, model, operations, and the Open Inference Protocol under /v2."""
