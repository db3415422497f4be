# The bearer token of the learner's Trainer service, read by the learner, the scheduler and every
# actor from the mounted file /run/secrets/traffic/token. Replace the value before applying, or
# create the Secret instead of applying this file:
#   kubectl -n traffic create secret generic learner-token --from-literal=token="$(openssl rand -hex 16)"
apiVersion: v1
kind: Secret
metadata:
  name: learner-token
  namespace: traffic
  labels:
    app.kubernetes.io/part-of: dr-marl-traffic
type: Opaque
stringData:
  token: replace-me-with-a-random-token
