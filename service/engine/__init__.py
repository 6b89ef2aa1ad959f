"""The engine: the one onnxruntime session factory, OpenVINO's plugin, the inference limiter, memory."""
