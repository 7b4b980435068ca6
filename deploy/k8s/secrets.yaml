# Fill these in (or create them with `kubectl create secret generic vpr-secrets --from-literal=...`);
# nothing here is a usable default. The gateway reads them.
apiVersion: v1
kind: Secret
metadata:
  name: vpr-secrets
  labels: {app.kubernetes.io/part-of: vpr}
type: Opaque
stringData:
  database-url: "postgresql+psycopg://vpr:REPLACE_ME@postgres:5432/vpr"
  first-admin-username: "admin"
  first-admin-password: "REPLACE_ME"
  metrics-token: "REPLACE_ME_WITH_16_OR_MORE_CHARACTERS"  # Prometheus's bearer token for the gateway's /metrics
