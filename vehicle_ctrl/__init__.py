"""Safe-RL intersection vehicle controller."""
