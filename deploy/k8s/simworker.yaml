# The workers: each pod runs one simworker process per CPU of its quota (--procs 0 reads the pod's cgroup
# cpu.max, so requests = limits = 4 CPUs gives 4 processes). Scale the pool with the replica count
# (kubectl -n deepsimho scale deployment/deepsimho-simworker --replicas=50); the spread constraint puts the
# pods on as many nodes as it can.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: deepsimho-simworker
  labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: simworker}
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: simworker}
  template:
    metadata:
      labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: simworker}
    spec:
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: simworker}
      terminationGracePeriodSeconds: 60  # a stopping worker finishes its batch and hands the rest back
      containers:
        - name: simworker
          image: deepsimho/simworker:0.1.0
          command: ["simworker", "serve", "--connect", "tcp/deepsimho-router:7447", "--procs", "0",
                    "--connect-timeout", "300", "--zenoh-config", "/etc/zenoh/client-secure.json5",
                    "--cache-dir", "/cache"]
          env:
            - {name: DEEPSIMHO_ZENOH_USER, value: worker}
            - {name: DEEPSIMHO_ZENOH_PASSWORD_FILE, value: /run/secrets/worker-password}
          resources:
            requests: {cpu: "4", memory: 2Gi}
            limits: {cpu: "4", memory: 4Gi}
          readinessProbe:
            exec:
              command: ["simworker", "ping", "--connect", "tcp/deepsimho-router:7447", "--this-host",
                        "--zenoh-config", "/etc/zenoh/client-secure.json5"]
            periodSeconds: 30
            timeoutSeconds: 15
          volumeMounts:
            - {name: config, mountPath: /etc/zenoh, readOnly: true}
            - {name: credentials, mountPath: /run/secrets, readOnly: true}
            - {name: cache, mountPath: /cache}
      volumes:
        - name: config
          configMap:
            name: deepsimho-zenoh-config
            items: [{key: client-secure.json5, path: client-secure.json5}]
        - name: credentials
          secret:
            secretName: deepsimho-zenoh-credentials
            items: [{key: worker-password, path: worker-password}]
        - name: cache  # CoACD decompositions; workers also fetch them from the trainer by content hash
          emptyDir: {sizeLimit: 2Gi}
