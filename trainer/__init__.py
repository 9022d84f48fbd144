"""The offline side of coexist: environments, PPO, impact-aware interaction policies, goal inference.

Owns the environments (``envs``, which import nothing else of the project), PPO and its
checkpoints, the paper's network sizes (``architecture``), the impact reward, goal inference, the
joint and GPL baselines, training plans and their executors, and the batch evaluation clients.
It imports ``policy_store``, and of the service only its clients, schema, blending and errors
(.importlinter; in-process evaluation runs the engine).
"""
