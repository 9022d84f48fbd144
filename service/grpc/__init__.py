"""The gRPC adapter (``coexist.v1.Inference`` on grpc.aio) and its synchronous Python client."""
