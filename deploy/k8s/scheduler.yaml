# The scheduler: hands each actor the demand mixture of its next 600 s window (here the fixed,
# even mixture). It keeps no state a restart would lose, so a Deployment.
apiVersion: v1
kind: Service
metadata:
  name: scheduler
  namespace: traffic
  labels:
    app.kubernetes.io/name: scheduler
    app.kubernetes.io/part-of: dr-marl-traffic
spec:
  selector:
    app.kubernetes.io/name: scheduler
  ports:
    - name: grpc
      port: 50061
      targetPort: grpc
      protocol: TCP
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: scheduler
  namespace: traffic
  labels:
    app.kubernetes.io/name: scheduler
    app.kubernetes.io/part-of: dr-marl-traffic
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: scheduler
  template:
    metadata:
      labels:
        app.kubernetes.io/name: scheduler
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
        - name: scheduler
          image: dr-marl-traffic:latest
          imagePullPolicy: IfNotPresent
          command:
            - scheduler
            - serve
            - --listen=0.0.0.0:50061
            - --mode=fixed
            - --even
            - --token-file=/run/secrets/traffic/token
            - --metrics=0.0.0.0:9100
          ports:
            - name: grpc
              containerPort: 50061
            - name: metrics
              containerPort: 9100
              protocol: TCP
          readinessProbe:
            grpc:
              port: 50061
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50061
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              memory: 512Mi
          volumeMounts:
            - name: token
              mountPath: /run/secrets/traffic
              readOnly: true
      volumes:
        - name: token
          secret:
            secretName: learner-token
