# KubeRay RayCluster for GMD Factory: a head that only schedules and an autoscaling group
# of CPU workers, all mounting one shared volume for corpora, datasets and the cache.
# Apply with: kubectl apply -f deploy/raycluster.yaml   (needs the KubeRay operator)
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: gmd-factory
  labels:
    app.kubernetes.io/name: gmd-factory
spec:
  # Must match the ray pin in requirements.lock and the image (tests/test_deploy.py).
  rayVersion: "2.60.0"
  enableInTreeAutoscaling: true
  autoscalerOptions:
    # Scale down idle workers after 5 minutes; annotation work comes in bursts.
    idleTimeoutSeconds: 300
  headGroupSpec:
    # Reachable inside the cluster only: never a LoadBalancer or NodePort. Ray's GCS,
    # client and dashboard ports can run code on every node.
    serviceType: ClusterIP
    rayStartParams:
      # The head runs no tasks, so a busy head never slows scheduling.
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
    template:
      spec:
        containers:
          - name: ray-head
            image: gmd-factory:0.1.0
            env: &ray-auth
              # Token authentication on every Ray process (Ray >= 2.52); the token is the
              # gmd-factory secret's ray-token, shared with the workers and the coordinator.
              - {name: RAY_AUTH_MODE, value: token}
              - name: RAY_AUTH_TOKEN
                valueFrom: {secretKeyRef: {name: gmd-factory, key: ray-token}}
            resources:
              requests: {cpu: "1", memory: 4Gi}
              limits: {cpu: "2", memory: 4Gi}
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            volumeMounts:
              - {name: gmd-data, mountPath: /data}
        volumes:
          - name: gmd-data
            persistentVolumeClaim: {claimName: gmd-data}
  workerGroupSpecs:
    - groupName: cpu-workers
      replicas: 2
      minReplicas: 0
      maxReplicas: 32
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: gmd-factory:0.1.0
              env: *ray-auth
              resources:
                # One shard task per CPU; a task holds one PyBullet client and one renderer.
                requests: {cpu: "4", memory: 8Gi}
                limits: {cpu: "4", memory: 8Gi}
              volumeMounts:
                - {name: gmd-data, mountPath: /data}
                # Ray's object store lives in /dev/shm.
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: gmd-data
              persistentVolumeClaim: {claimName: gmd-data}
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 2Gi}
---
# The volume every pod shares: ReadWriteMany, so workers write shards the driver commits.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gmd-data
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 200Gi}
