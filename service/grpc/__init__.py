"""The gRPC adapter (``coexist.v1.Inference`` on grpc.aio) and its synchronous Python client.

The servers (``server``: inference; ``registry``: the store's reads and alias moves) import the
engine, the store and the service's checks, auth and errors; the client (``client``) imports only
the service's client errors and the generated stubs, so the trainer's evaluation may use it.
"""
