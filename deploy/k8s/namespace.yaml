# Everything of the training service lives in one namespace.
apiVersion: v1
kind: Namespace
metadata:
  name: traffic
  labels:
    app.kubernetes.io/part-of: dr-marl-traffic
