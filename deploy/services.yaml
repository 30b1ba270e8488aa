# The factory's services beside the RayCluster (raycluster.yaml): the job store in
# PostgreSQL, the coordinator (the Ray driver that runs queued jobs) and the REST API.
# Apply after the cluster:  kubectl apply -f deploy/raycluster.yaml -f deploy/services.yaml
# Set the two secrets first (kubectl create secret generic gmd-factory ...), never commit them.
apiVersion: v1
kind: Secret
metadata:
  name: gmd-factory
type: Opaque
stringData:
  # Placeholders: replace before applying. The API refuses to start without a token.
  api-token: "CHANGE-ME"
  ray-token: "CHANGE-ME"  # RAY_AUTH_TOKEN of the Ray head, workers and coordinator
  database-url: "postgresql+psycopg://gmd:CHANGE-ME@gmd-postgres:5432/gmd"
  postgres-password: "CHANGE-ME"
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gmd-postgres
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 10Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gmd-postgres
spec:
  replicas: 1
  # One writer: never two postgres pods on one volume.
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: gmd-postgres}
  template:
    metadata:
      labels: {app: gmd-postgres}
    spec:
      containers:
        - name: postgres
          image: postgres:16
          env:
            - {name: POSTGRES_USER, value: gmd}
            - {name: POSTGRES_DB, value: gmd}
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: gmd-factory, key: postgres-password}}
            - {name: PGDATA, value: /var/lib/postgresql/data/pgdata}
          ports:
            - {containerPort: 5432, name: postgres}
          readinessProbe:
            exec: {command: ["pg_isready", "-U", "gmd"]}
          volumeMounts:
            - {name: data, mountPath: /var/lib/postgresql/data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: gmd-postgres}
---
apiVersion: v1
kind: Service
metadata:
  name: gmd-postgres
spec:
  selector: {app: gmd-postgres}
  ports:
    - {port: 5432, targetPort: postgres}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gmd-coordinator
spec:
  # One coordinator is enough; a second would only wait (jobs are claimed atomically).
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: gmd-coordinator}
  template:
    metadata:
      labels: {app: gmd-coordinator}
    spec:
      containers:
        - name: coordinator
          image: gmd-factory:0.1.0
          command: ["gmd", "coordinator"]
          env:
            # KubeRay names the head's service <cluster>-head-svc; Ray reads RAY_ADDRESS.
            - {name: RAY_ADDRESS, value: "gmd-factory-head-svc:6379"}
            - {name: RAY_AUTH_MODE, value: token}
            - name: RAY_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: gmd-factory, key: ray-token}}
            - name: GMD_DATABASE_URL
              valueFrom: {secretKeyRef: {name: gmd-factory, key: database-url}}
          resources:
            requests: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - {name: gmd-data, mountPath: /data}
      volumes:
        - name: gmd-data
          persistentVolumeClaim: {claimName: gmd-data}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gmd-api
spec:
  replicas: 2
  selector:
    matchLabels: {app: gmd-api}
  template:
    metadata:
      labels: {app: gmd-api}
    spec:
      containers:
        - name: api
          image: gmd-factory:0.1.0
          command: ["gmd", "serve", "--host", "0.0.0.0", "--port", "8000"]
          env:
            - {name: GMD_DATA_ROOT, value: /data}
            - name: GMD_DATABASE_URL
              valueFrom: {secretKeyRef: {name: gmd-factory, key: database-url}}
            - name: GMD_API__TOKEN
              valueFrom: {secretKeyRef: {name: gmd-factory, key: api-token}}
          ports:
            - {containerPort: 8000, name: http}
          readinessProbe:
            httpGet: {path: /healthz, port: http}
          resources:
            requests: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - {name: gmd-data, mountPath: /data}
      volumes:
        - name: gmd-data
          persistentVolumeClaim: {claimName: gmd-data}
---
# Cluster-internal; expose it through your ingress with TLS, never Ray's own ports.
apiVersion: v1
kind: Service
metadata:
  name: gmd-api
spec:
  selector: {app: gmd-api}
  ports:
    - {port: 8000, targetPort: http, name: http}
---
# Only the cluster's own pods and the coordinator may reach the Ray head's ports, whatever
# else runs in the namespace: the token is the second lock, this the first.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: gmd-ray-head
spec:
  podSelector:
    matchLabels: {ray.io/cluster: gmd-factory, ray.io/node-type: head}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector: {matchLabels: {ray.io/cluster: gmd-factory}}
        - podSelector: {matchLabels: {app: gmd-coordinator}}
      ports:
        - {port: 6379, protocol: TCP}
        - {port: 8265, protocol: TCP}
        - {port: 10001, protocol: TCP}
