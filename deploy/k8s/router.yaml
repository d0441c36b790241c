# The Zenoh router every PACT process and robot connects to, over mTLS with the access control
# (docs/deploy.md, "Kubernetes"). Robots outside the cluster reach it on the nodes' port 30447;
# its certificate must name what they dial (`pact security init --host NAME`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pact-router
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: router}
    spec:
      securityContext: {runAsUser: 10010, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: router
          image: pact-serving:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "router", "--listen", "tls/0.0.0.0:7447"]
          env:
            - {name: ZENOH_CONFIG, value: /security/router/zenoh.json5}
          ports:
            - {name: zenoh, containerPort: 7447}
          livenessProbe: &health
            exec:
              command: ["pact", "serve", "health", "router", "--connect", "tls/localhost:7447",
                        "--zenoh-config", "/security/router/probe.json5"]
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe: *health
          # Requests: the peak measured beside 25 robots at 13 Hz, with headroom (docs/deploy.md).
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {cpu: 500m, memory: 256Mi}
          volumeMounts:
            - {name: ca, mountPath: /security/ca, readOnly: true}
            - {name: identity, mountPath: /security/router, readOnly: true}
      volumes:
        # optional: false is Kubernetes' default; podman 4.3's kube play crashes without it.
        - {name: ca, secret: {secretName: pact-ca, optional: false, defaultMode: 0440}}
        - {name: identity, secret: {secretName: pact-router, optional: false, defaultMode: 0440}}
---
apiVersion: v1
kind: Service
metadata:
  name: pact-router
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: router}
spec:
  type: NodePort
  selector: {app.kubernetes.io/name: pact, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, nodePort: 30447}
