# Scale on CPU: the refiner is CPU-bound (render + ONNX), so utilisation of the 1-core request
# tracks load.  70 % leaves headroom for the time a new pod needs to load its model.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: gmflow-refiner
  labels: { app.kubernetes.io/name: gmflow-refiner }
spec:
  scaleTargetRef: { apiVersion: apps/v1, kind: Deployment, name: gmflow-refiner }
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: { type: Utilization, averageUtilization: 70 }
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies: [{ type: Pods, value: 2, periodSeconds: 30 }]
    scaleDown:
      stabilizationWindowSeconds: 300  # do not drop capacity on a short lull
      policies: [{ type: Pods, value: 1, periodSeconds: 60 }]
