"""The offline side of coexist: environments, PPO, impact-aware interaction policies, goal inference."""
