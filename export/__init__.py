"""Offline ONNX export of monoResMatch with its post-processing inside the graph, verified against PyTorch."""
