"""The online side of coexist: blending, the engine, the REST and gRPC adapters, the client.

Owns the blending rule (``blending``), the engine that loads policies and answers a step
(``engine``), the REST and gRPC adapters over it, the operator console, the clients, and the
``coexist`` command (``cli``, the composition root that mounts every subcommand). It imports
``policy_store``, and of the trainer only the environment registry ``trainer.envs``
(.importlinter lists the known exceptions).
"""
