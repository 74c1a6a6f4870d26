"""Reinforcement learning and evaluation: PPO (Table 5) as one jitted scan, the subgoal
environment it trains on, and the one evaluation loop (:mod:`moec_jax.rl.rollout`)."""
