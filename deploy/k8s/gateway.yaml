# The HTTP gateway for tooling (/predict, /model, /metrics). It binds beyond loopback, so it
# requires a bearer token: the Secret pact-gateway-token's key `token`
# (kubectl create secret generic pact-gateway-token --from-literal=token=$(openssl rand -hex 24)).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pact-gateway
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: gateway}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: gateway}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: gateway}
    spec:
      securityContext: {runAsUser: 10014, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: gateway
          image: pact-serving:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "gateway", "--host", "0.0.0.0", "--port", "8000", "--mode", "client",
                 "--connect", "tls/pact-router:7447", "--token-file", "/security/gateway-token/token"]
          env:
            - {name: ZENOH_CONFIG, value: /security/gateway/zenoh.json5}
          ports:
            - {name: http, containerPort: 8000}
          # KServe/Triton's probes: live while the process answers, ready once a backbone does.
          livenessProbe:
            httpGet: {path: /v2/health/live, port: http}
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 5
          readinessProbe:
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 5
            timeoutSeconds: 5
          # Requests: the peak measured beside 25 robots at 13 Hz, with headroom (docs/deploy.md).
          resources:
            requests: {cpu: 100m, memory: 96Mi}
            limits: {cpu: 500m, memory: 512Mi}
          volumeMounts:
            - {name: ca, mountPath: /security/ca, readOnly: true}
            - {name: identity, mountPath: /security/gateway, readOnly: true}
            - {name: token, mountPath: /security/gateway-token, readOnly: true}
      volumes:
        - {name: ca, secret: {secretName: pact-ca, optional: false, defaultMode: 0440}}
        - {name: identity, secret: {secretName: pact-gateway, optional: false, defaultMode: 0440}}
        - {name: token, secret: {secretName: pact-gateway-token, optional: false, defaultMode: 0440}}
---
apiVersion: v1
kind: Service
metadata:
  name: pact-gateway
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: gateway}
spec:
  selector: {app.kubernetes.io/name: pact, app.kubernetes.io/component: gateway}
  ports:
    - {name: http, port: 8000, targetPort: http}
