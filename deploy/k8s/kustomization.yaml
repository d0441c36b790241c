# kubectl apply -k deploy/k8s after the Secrets (docs/deploy.md, "Kubernetes").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - router.yaml
  - backbone.yaml
  - heads.yaml
  - monitor.yaml
  - gateway.yaml
