# DMIN-serve on Kubernetes: the base. Render with `kubectl kustomize deploy/k8s/base`; deploy an
# overlay (overlays/example) that sets the namespace and the image. docs/deploy.md explains
# the numbers (resources, probes, termination) and how to scale.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
