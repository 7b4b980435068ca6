"""The network tiers: thin gRPC/HTTP shells over the vpr library."""
