"""The gateway (services/gateway): API, auth, database, curl, and re-ranking through the session cluster."""
