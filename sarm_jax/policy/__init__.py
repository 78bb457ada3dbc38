"""Policy learning: Reward-Aligned Behaviour Cloning weights (paper Eq. 3-7) and diffusion noise
schedules for the diffusion policy."""
