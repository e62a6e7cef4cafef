# An example overlay: the namespace, your registry's image, a larger HPA ceiling and quieter
# logs. Copy it, change the image, create the token Secret (docs/deploy.md), then
#   kubectl apply -k deploy/k8s/overlays/example
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dmin
resources:
  - namespace.yaml
  - ../../base
images:
  - name: dmin-serve
    newName: registry.example.com/dmin-serve
    newTag: 0.1.0
patches:
  - target:
      kind: HorizontalPodAutoscaler
      name: dmin-serve
    patch: |-
      - op: replace
        path: /spec/maxReplicas
        value: 12
  - target:
      kind: Deployment
      name: dmin-serve
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: DMIN_LOG_LEVEL
          value: warning
