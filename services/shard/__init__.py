"""Shard service: one city's gallery index over gRPC (python -m services.shard)."""
