"""Behaviour agents and offline-data recording on the MJX safety tasks.

    train.ppo_lagrangian   PPO-Lagrangian (PID multiplier, scheduled cost limit), snapshots along training
    train.record           roll out snapshots, grid-filter, write DSRL-format HDF5; dataset cards and stats
"""
