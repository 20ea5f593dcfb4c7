"""The LAPP training loop (paper Algorithm 2) over rsl_rl's PPO: collect -> label -> fit -> PPO."""
