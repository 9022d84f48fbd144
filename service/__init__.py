"""The online side of coexist: blending, the engine, the REST and gRPC adapters, the client."""
