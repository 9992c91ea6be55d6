"""Training: optimiser and schedule (the official recipe), the loop, and its Ray wrapper."""
