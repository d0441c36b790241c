# The latency-budget monitor; Prometheus scrapes its /metrics (the pod annotations below, or
# docker/prometheus/prometheus.yml's job for a static set-up).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pact-monitor
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: monitor}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: monitor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: monitor}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      securityContext: {runAsUser: 10013, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: monitor
          image: pact-serving:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "monitor", "--mode", "client", "--connect", "tls/pact-router:7447",
                 "--metrics-host", "0.0.0.0", "--metrics-port", "9464"]
          env:
            - {name: ZENOH_CONFIG, value: /security/monitor/zenoh.json5}
          ports:
            - {name: metrics, containerPort: 9464}
          livenessProbe: &health
            exec:
              command: ["pact", "serve", "health", "monitor", "--connect", "tls/pact-router:7447"]
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe: *health
          # Requests: the peak measured beside 25 robots at 13 Hz, with headroom (docs/deploy.md).
          resources:
            requests: {cpu: 50m, memory: 64Mi}
            limits: {cpu: 250m, memory: 256Mi}
          volumeMounts:
            - {name: ca, mountPath: /security/ca, readOnly: true}
            - {name: identity, mountPath: /security/monitor, readOnly: true}
      volumes:
        - {name: ca, secret: {secretName: pact-ca, optional: false, defaultMode: 0440}}
        - {name: identity, secret: {secretName: pact-monitor, optional: false, defaultMode: 0440}}
---
apiVersion: v1
kind: Service
metadata:
  name: pact-monitor
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: monitor}
spec:
  selector: {app.kubernetes.io/name: pact, app.kubernetes.io/component: monitor}
  ports:
    - {name: metrics, port: 9464, targetPort: metrics}
