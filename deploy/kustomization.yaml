# The pool on Kubernetes: `kubectl apply -k deploy/` (after deploy/make-secrets.sh deploy/secrets).
# Here, not in deploy/k8s/, so that the router and client configs are deploy/zenoh's own files (kustomize
# reads files only at or below the kustomization's folder). deploy/README.md: "Kubernetes".
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: deepsimho
resources:
  - k8s/namespace.yaml
  - k8s/router.yaml
  - k8s/simworker.yaml
  - k8s/trainer.yaml
configMapGenerator:
  - name: deepsimho-zenoh-config
    files:
      - zenoh/router-secure.json5
      - zenoh/client-secure.json5
secretGenerator:
  # written by deploy/make-secrets.sh; git-ignored, never in the repository
  - name: deepsimho-zenoh-credentials
    files:
      - secrets/zenoh-credentials.txt
      - secrets/worker-password
      - secrets/trainer-password
      - secrets/observer-password
