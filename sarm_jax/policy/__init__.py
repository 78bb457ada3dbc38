"""Policy learning: Reward-Aligned Behaviour Cloning weights (paper Eq. 3-7), diffusion noise
schedules for the diffusion policy, and its closed-loop evaluation in MJX (`rollouts`)."""
