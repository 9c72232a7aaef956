"""The environments: PettingZoo Parallel/AEC, the batched env, and the leader-choice env."""
