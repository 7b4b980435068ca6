"""The embedder service (services/embedder) over real gRPC."""
