# The three head workers, one Deployment each (scale each with its replicas, as `--scale
# head-policy=2` does in compose). All three share the `head` identity.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pact-head-policy
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-policy}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-policy}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-policy}
    spec:
      securityContext: {runAsUser: 10012, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: head
          image: pact-serving:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "head", "policy", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/pact-router:7447"]
          env:
            - {name: ZENOH_CONFIG, value: /security/head/zenoh.json5}
          livenessProbe: &health
            exec:
              command: ["pact", "serve", "health", "head/policy", "--connect", "tls/pact-router:7447"]
            initialDelaySeconds: 15
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe: *health
          # Requests: the peak measured beside 25 robots at 13 Hz, with headroom (docs/deploy.md).
          resources:
            requests: {cpu: 100m, memory: 96Mi}
            limits: {cpu: 500m, memory: 512Mi}
          volumeMounts:
            - {name: ca, mountPath: /security/ca, readOnly: true}
            - {name: identity, mountPath: /security/head, readOnly: true}
      volumes:
        - {name: ca, secret: {secretName: pact-ca, optional: false, defaultMode: 0440}}
        - {name: identity, secret: {secretName: pact-head, optional: false, defaultMode: 0440}}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pact-head-odometry
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-odometry}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-odometry}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-odometry}
    spec:
      securityContext: {runAsUser: 10012, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: head
          image: pact-serving:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "head", "odometry", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/pact-router:7447"]
          env:
            - {name: ZENOH_CONFIG, value: /security/head/zenoh.json5}
          livenessProbe: &health
            exec:
              command: ["pact", "serve", "health", "head/odometry", "--connect", "tls/pact-router:7447"]
            initialDelaySeconds: 15
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe: *health
          # Requests: the peak measured beside 25 robots at 13 Hz, with headroom (docs/deploy.md).
          resources:
            requests: {cpu: 100m, memory: 96Mi}
            limits: {cpu: 500m, memory: 512Mi}
          volumeMounts:
            - {name: ca, mountPath: /security/ca, readOnly: true}
            - {name: identity, mountPath: /security/head, readOnly: true}
      volumes:
        - {name: ca, secret: {secretName: pact-ca, optional: false, defaultMode: 0440}}
        - {name: identity, secret: {secretName: pact-head, optional: false, defaultMode: 0440}}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pact-head-mapping
  labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-mapping}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-mapping}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pact, app.kubernetes.io/component: head-mapping}
    spec:
      securityContext: {runAsUser: 10012, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: head
          image: pact-serving:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "head", "mapping", "--bundle", "/bundle", "--mode", "client", "--connect", "tls/pact-router:7447"]
          env:
            - {name: ZENOH_CONFIG, value: /security/head/zenoh.json5}
          livenessProbe: &health
            exec:
              command: ["pact", "serve", "health", "head/mapping", "--connect", "tls/pact-router:7447"]
            initialDelaySeconds: 15
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe: *health
          # Requests: the peak measured beside 25 robots at 13 Hz, with headroom (docs/deploy.md).
          resources:
            requests: {cpu: 100m, memory: 96Mi}
            limits: {cpu: 500m, memory: 512Mi}
          volumeMounts:
            - {name: ca, mountPath: /security/ca, readOnly: true}
            - {name: identity, mountPath: /security/head, readOnly: true}
      volumes:
        - {name: ca, secret: {secretName: pact-ca, optional: false, defaultMode: 0440}}
        - {name: identity, secret: {secretName: pact-head, optional: false, defaultMode: 0440}}
