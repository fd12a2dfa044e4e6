# The trainer: a Job on one GPU (nvidia.com/gpu: needs the NVIDIA device plugin), the synthetic data set
# then training with Algorithm 1 through the workers; data, checkpoints and the label cache on a volume.
# For DexYCB or HO3D put the data set on the volume and change the command (docs/training.md).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: deepsimho-trainer
  labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: trainer}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 20Gi}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: deepsimho-trainer
  labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: trainer}
spec:
  backoffLimit: 2  # a restarted trainer resumes from its last checkpoint
  template:
    metadata:
      labels: {app.kubernetes.io/name: deepsimho, app.kubernetes.io/component: trainer}
    spec:
      restartPolicy: OnFailure
      containers:
        - name: trainer
          image: deepsimho/trainer:0.1.0
          command: ["sh", "-c", "trainer synth --out /work/data/synth --num 240 --image-size 96
                    --connect tcp/deepsimho-router:7447 --zenoh-config /etc/zenoh/client-secure.json5 --quiet
                    && exec trainer train --config synthetic-cpu data.root=/work/data/synth out_dir=/work/checkpoints
                    model.image_size=96 pool.connect=tcp/deepsimho-router:7447
                    pool.zenoh_config=/etc/zenoh/client-secure.json5 pool.label_cache=/work/labels.sqlite
                    train.device=cuda"]
          env:
            - {name: DEEPSIMHO_ZENOH_USER, value: trainer}
            - {name: DEEPSIMHO_ZENOH_PASSWORD_FILE, value: /run/secrets/trainer-password}
          resources:
            requests: {cpu: "4", memory: 16Gi}
            limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: 1}
          volumeMounts:
            - {name: config, mountPath: /etc/zenoh, readOnly: true}
            - {name: credentials, mountPath: /run/secrets, readOnly: true}
            - {name: work, mountPath: /work}
      volumes:
        - name: config
          configMap:
            name: deepsimho-zenoh-config
            items: [{key: client-secure.json5, path: client-secure.json5}]
        - name: credentials
          secret:
            secretName: deepsimho-zenoh-credentials
            items: [{key: trainer-password, path: trainer-password}]
        - name: work
          persistentVolumeClaim: {claimName: deepsimho-trainer}
