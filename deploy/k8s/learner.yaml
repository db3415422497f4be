# The learner: one pod with a stable name (learner-0) and its own volume for checkpoints
# (volumeClaimTemplates: one PersistentVolumeClaim, kept across restarts). On SIGTERM it finishes
# its update and writes the final checkpoint within terminationGracePeriodSeconds; a restarted
# pod resumes from that checkpoint when one exists.
apiVersion: v1
kind: Service
metadata:
  name: learner
  namespace: traffic
  labels:
    app.kubernetes.io/name: learner
    app.kubernetes.io/part-of: dr-marl-traffic
spec:
  # Headless: `learner` resolves to the pod itself (the StatefulSet's governing service).
  clusterIP: None
  selector:
    app.kubernetes.io/name: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  namespace: traffic
  labels:
    app.kubernetes.io/name: learner
    app.kubernetes.io/part-of: dr-marl-traffic
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: learner
        app.kubernetes.io/part-of: dr-marl-traffic
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        runAsNonRoot: true
      containers:
        - name: learner
          # Built by deploy/build-image.sh; push it to the cluster's registry and name it here.
          image: dr-marl-traffic:latest
          imagePullPolicy: IfNotPresent
          command:
            - learner
            - serve-train
            - --listen=0.0.0.0:50051
            - --checkpoint-dir=/data/checkpoints
            - --config=/app/configs/learner.toml
            - --resume-latest
            - --rollouts=10
            - --checkpoint-every=10
            - --token-file=/run/secrets/traffic/token
            - --metrics=0.0.0.0:9100
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
              protocol: TCP
          # Kubernetes asks the gRPC health service itself (grpc probes, GA since 1.27).
          readinessProbe:
            grpc:
              port: 50051
              service: traffic.v1.Trainer
            periodSeconds: 5
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 20
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: state
              mountPath: /data
            - name: token
              mountPath: /run/secrets/traffic
              readOnly: true
            # /dev/shm for the iceoryx2 transport when actors share the pod's node.
            - name: shm
              mountPath: /dev/shm
      volumes:
        - name: token
          secret:
            secretName: learner-token
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi
  volumeClaimTemplates:
    - metadata:
        name: state
        labels:
          app.kubernetes.io/name: learner
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
