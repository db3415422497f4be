# The actors: identical replicas, one SUMO each, on any node; they reach the learner and the
# scheduler by their Service names over gRPC. Scale with
#   kubectl -n traffic scale deployment/actor --replicas=N
# Each replica draws its seed from its pod name (--seed=host), so replicas run different episodes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  namespace: traffic
  labels:
    app.kubernetes.io/name: actor
    app.kubernetes.io/part-of: dr-marl-traffic
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: actor
        app.kubernetes.io/part-of: dr-marl-traffic
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        runAsNonRoot: true
      containers:
        - name: actor
          image: dr-marl-traffic:latest
          imagePullPolicy: IfNotPresent
          command:
            - actor
            - --config=/app/configs/actor.toml
            - train-worker
            - --learner=http://learner:50051
            - --scheduler=http://scheduler:50061
            - --token-file=/run/secrets/traffic/token
            - --horizon=900
            - --chunk-steps=600
            - --seed=host
            - --metrics=0.0.0.0:9100
          ports:
            - name: metrics
              containerPort: 9100
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          volumeMounts:
            - name: token
              mountPath: /run/secrets/traffic
              readOnly: true
            # The network cache (netconvert output), rebuilt at each pod start.
            - name: cache
              mountPath: /app/.cache
      volumes:
        - name: token
          secret:
            secretName: learner-token
        - name: cache
          emptyDir: {}
