"""GWM-VLA training: recipes, distributed wrapping, optimisation, checkpoints, the loop, export."""
