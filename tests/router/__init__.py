"""The router service (services/router) over real shards, and the cluster under faults."""
