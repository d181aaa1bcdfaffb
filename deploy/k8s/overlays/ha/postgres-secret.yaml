# The PostgreSQL store's URL (MICROSWIM_DB_URL). A placeholder: the service cannot connect with it,
# so nothing runs against a database it was not given. Replace it without committing the value:
#
#   kubectl -n microswim create secret generic microswim-postgres \
#     --from-literal=url='postgres://microswim:PASSWORD@postgres.db.svc:5432/microswim' \
#     --dry-run=client -o yaml | kubectl apply -f -
#
# The role needs CREATE on the database the first time (migrations run at start-up, once).
apiVersion: v1
kind: Secret
metadata:
  name: microswim-postgres
  labels:
    app.kubernetes.io/name: microswim
type: Opaque
stringData:
  url: "postgres://REPLACE-USER:REPLACE-PASSWORD@REPLACE-HOST:5432/microswim"
