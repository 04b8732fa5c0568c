# Headless: DNS answers with every ready pod's address, so a gRPC client that resolves
# dns:///a4a.<namespace>.svc.cluster.local:50051 with round_robin balances calls itself. A
# ClusterIP Service would balance connections only, and a gRPC client keeps one connection.
apiVersion: v1
kind: Service
metadata:
  name: a4a
  labels:
    app.kubernetes.io/name: a4a
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: a4a
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9187
      targetPort: metrics
      appProtocol: http
