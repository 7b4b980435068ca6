"""Router service: geographic fan-out over shards, exact top-k merge, coverage (python -m services.router)."""
