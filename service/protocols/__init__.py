"""Wire protocols independent of the transport: the Open Inference Protocol (v2) codec."""
