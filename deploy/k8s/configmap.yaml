# The model list the server reads (--config); checkpoint paths point into the models volume.
apiVersion: v1
kind: ConfigMap
metadata:
  name: a4a-models
  labels:
    app.kubernetes.io/name: a4a
data:
  models.toml: |
    # docs/operations.md, "The TOML model list". Paths are checkpoint directories on the
    # a4a-models volume, mounted read-only at /models.
    [[models]]
    name = "pi0_libero"
    path = "/models/pi0_libero"
    max_batch = 1
