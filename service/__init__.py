"""The depth service: FastAPI + onnxruntime on CPU. Imports no torch."""
