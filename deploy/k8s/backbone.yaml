# The backbone: two replicas that share the robots between them and take over a lost one's
# robots, as `pact up --backbones 2` does (docs/server.md). Each serves the image's /bundle.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pact-backbone
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: backbone}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: backbone}
  strategy:
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: backbone}
    spec:
      securityContext: {runAsUser: 10011, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: backbone
          image: pact-serving:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "backbone", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/pact-router:7447",
                 "--threads", "2"]
          env:
            - {name: ZENOH_CONFIG, value: /security/backbone/zenoh.json5}
          livenessProbe: &health
            exec:
              command: ["pact", "serve", "health", "backbone", "--connect", "tls/pact-router:7447"]
            initialDelaySeconds: 15
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe: *health
          # Requests: the peak measured beside 25 robots at 13 Hz, with headroom (docs/deploy.md).
          resources:
            requests: {cpu: 500m, memory: 128Mi}
            limits: {cpu: "2", memory: 1Gi}
          volumeMounts:
            - {name: ca, mountPath: /security/ca, readOnly: true}
            - {name: identity, mountPath: /security/backbone, readOnly: true}
      volumes:
        - {name: ca, secret: {secretName: pact-ca, optional: false, defaultMode: 0440}}
        - {name: identity, secret: {secretName: pact-backbone, optional: false, defaultMode: 0440}}
