"""The shard service (services/shard) over real gRPC."""
