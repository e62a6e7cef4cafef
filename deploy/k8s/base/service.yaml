apiVersion: v1
kind: Service
metadata:
  name: dmin-serve
  labels:
    app.kubernetes.io/name: dmin-serve
    app.kubernetes.io/component: api
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: dmin-serve
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
