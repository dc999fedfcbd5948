"""Examples: a stable-baselines3 PPO policy trained on the env (train_ppo.py) and its agent (ppo_agent.py)."""
