# The bootstrap admin API key (MICROSWIM_BOOTSTRAP_KEY). The value below is a placeholder that
# the service refuses ("not an API token"), so a cluster never runs with a published key.
# Replace it before the first start, without committing the real value:
#
#   kubectl -n microswim create secret generic microswim-bootstrap \
#     --from-literal=bootstrap-key="$(microswim keys token)" --dry-run=client -o yaml \
#     | kubectl apply -f -
#
# Then create per-lab keys through the API with it (POST /v1/keys, admin) and keep the
# bootstrap key for administration only.
apiVersion: v1
kind: Secret
metadata:
  name: microswim-bootstrap
  labels:
    app.kubernetes.io/name: microswim
type: Opaque
stringData:
  bootstrap-key: "REPLACE-WITH-microswim-keys-token"
