"""deploy/ manifests and the one-command launcher (services/launch)."""
