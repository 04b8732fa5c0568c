# Scales on a4a's own load: requests admitted but not yet in a batch (a4a_queue_depth, summed
# over the pod's models) and open robot sessions, as the Prometheus adapter rules of
# docs/deploy.md expose them through the custom metrics API.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: a4a
  labels:
    app.kubernetes.io/name: a4a
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: a4a
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: a4a_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
    - type: Pods
      pods:
        metric:
          name: a4a_sessions_open
        target:
          type: AverageValue
          averageValue: "16"
  behavior:
    # Load from robots comes and goes in seconds; a removed replica ends its sessions.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
