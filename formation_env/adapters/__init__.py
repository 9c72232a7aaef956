"""Adapters to other libraries' interfaces (stable-baselines3, BenchMARL), each imported on use."""
