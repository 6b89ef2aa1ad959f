"""The Open Inference Protocol over gRPC (`inference.GRPCInferenceService`), beside `service.http`'s REST."""
