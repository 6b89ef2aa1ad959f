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
