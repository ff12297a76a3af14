"""Vectorized evaluation: episode runner, statistics, reports, remote policies, shards."""
