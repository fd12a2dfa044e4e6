# The Zenoh router (the secure config: user/password and access control by role), one replica, and the
# Service every worker and trainer connects to: tcp/deepsimho-router:7447 inside the cluster.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: deepsimho-router
  labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: router}
    spec:
      containers:
        - name: router
          image: eclipse/zenoh:1.10.2
          args: ["--config", "/etc/zenoh/router-secure.json5"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "2", memory: 1Gi}
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 5
          volumeMounts:
            - {name: config, mountPath: /etc/zenoh, readOnly: true}
            - {name: credentials, mountPath: /run/secrets, readOnly: true}
      volumes:
        - name: config
          configMap:
            name: deepsimho-zenoh-config
            items: [{key: router-secure.json5, path: router-secure.json5}]
        - name: credentials
          secret:
            secretName: deepsimho-zenoh-credentials
            items: [{key: zenoh-credentials.txt, path: zenoh-credentials.txt}]
---
apiVersion: v1
kind: Service
metadata:
  name: deepsimho-router
  labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
