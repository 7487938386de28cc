# Voluntary disruptions (node drains, upgrades) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: gmflow-refiner
  labels: { app.kubernetes.io/name: gmflow-refiner }
spec:
  minAvailable: 1
  selector:
    matchLabels: { app.kubernetes.io/name: gmflow-refiner }
