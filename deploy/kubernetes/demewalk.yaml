# demewalk on Kubernetes: a Zenoh router Service, a master with a persistent volume, and a worker
# Deployment to scale. One image for all three (deploy/build-image.sh; push it to your registry and
# change `image:`), with the commands, port and volume of deploy/compose/compose.yaml
# (tests/test_deploy.py holds the two in agreement):
#   kubectl apply -f deploy/kubernetes/demewalk.yaml
#   kubectl scale deployment/demewalk-worker --replicas=50
apiVersion: apps/v1
kind: Deployment
metadata:
  name: demewalk-router
spec:
  replicas: 1
  selector: { matchLabels: { app: demewalk-router } }
  template:
    metadata: { labels: { app: demewalk-router } }
    spec:
      containers:
        - name: router
          image: demewalk:latest
          args: ["router", "--listen", "tcp/0.0.0.0:7447"]
          ports: [{ containerPort: 7447, name: zenoh }]
---
apiVersion: v1
kind: Service
metadata:
  name: router
spec:
  selector: { app: demewalk-router }
  ports: [{ port: 7447, targetPort: 7447, name: zenoh }]
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: demewalk-data
spec:
  accessModes: ["ReadWriteOnce"]
  resources: { requests: { storage: 5Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: demewalk-master
spec:
  replicas: 1
  strategy: { type: Recreate }  # one master per database file
  selector: { matchLabels: { app: demewalk-master } }
  template:
    metadata: { labels: { app: demewalk-master } }
    spec:
      # SIGTERM is a clean stop of the master; give a generation's commit time to end.
      terminationGracePeriodSeconds: 30
      containers:
        - name: master
          image: demewalk:latest
          args: ["master", "--db", "/data/demewalk.db", "--connect", "tcp/router:7447", "--generations", "5000"]
          volumeMounts: [{ name: demewalk-data, mountPath: /data }]
      volumes:
        - name: demewalk-data
          persistentVolumeClaim: { claimName: demewalk-data }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: demewalk-worker
spec:
  replicas: 4
  selector: { matchLabels: { app: demewalk-worker } }
  template:
    metadata: { labels: { app: demewalk-worker } }
    spec:
      containers:
        - name: worker
          image: demewalk:latest
          args: ["worker", "--connect", "tcp/router:7447", "--processes", "1"]
          resources: { requests: { cpu: "1" }, limits: { cpu: "1" } }
