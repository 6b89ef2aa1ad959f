apiVersion: v1
kind: Service
metadata:
  name: monoresmatch
  labels:
    app.kubernetes.io/name: monoresmatch
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: monoresmatch
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
    # Open Inference Protocol over gRPC, HTTP/2 cleartext (docs/service.md). gRPC keeps connections open, so
    # this Service balances connections, not requests (docs/deployment.md).
    - name: grpc
      port: 8081
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
