# Headless Service: DNS returns every ready pod's address, so balancing happens per request in
# the client or in Envoy, not per connection in kube-proxy (which would pin a long-lived HTTP/2
# connection to one pod):
#   Python/gRPC client:  dns:///gmflow-refiner.<namespace>.svc.cluster.local:50051 with the
#                        channel option ("grpc.lb_policy_name", "round_robin")
#   Envoy:               python deploy/render_envoy.py --discovery STRICT_DNS \
#                          --upstream gmflow-refiner.<namespace>.svc.cluster.local:50051
apiVersion: v1
kind: Service
metadata:
  name: gmflow-refiner
  labels: { app.kubernetes.io/name: gmflow-refiner }
spec:
  clusterIP: None
  publishNotReadyAddresses: false  # only pods whose readiness probe says SERVING
  selector: { app.kubernetes.io/name: gmflow-refiner }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c }
    - { name: metrics, port: 9090, targetPort: metrics, protocol: TCP }
