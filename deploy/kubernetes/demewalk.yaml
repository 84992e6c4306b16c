# demewalk on Kubernetes: a Zenoh router Service, a master with a persistent volume, and a worker
# Deployment to scale:   kubectl apply -f deploy/kubernetes/demewalk.yaml
#                        kubectl scale deployment/demewalk-worker --replicas=50
apiVersion: v1
kind: ConfigMap
metadata:
  name: demewalk-zenoh
data:
  router.json5: |
    {
      mode: "router",
      listen: { endpoints: ["tcp/0.0.0.0:7447"] },
      scouting: { multicast: { enabled: false }, gossip: { enabled: true } },
    }
---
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
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          args: ["-c", "/etc/zenoh/router.json5"]
          ports: [{ containerPort: 7447, name: zenoh }]
          volumeMounts: [{ name: zenoh-config, mountPath: /etc/zenoh }]
      volumes:
        - name: zenoh-config
          configMap: { name: demewalk-zenoh }
---
apiVersion: v1
kind: Service
metadata:
  name: demewalk-router
spec:
  selector: { app: demewalk-router }
  ports: [{ port: 7447, targetPort: 7447, name: zenoh }]
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: demewalk-db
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
      containers:
        - name: master
          image: demewalk:latest
          args: ["master", "--db", "/data/demewalk.db", "--connect", "tcp/demewalk-router:7447",
                 "--generations", "5000"]
          volumeMounts: [{ name: db, mountPath: /data }]
      volumes:
        - name: db
          persistentVolumeClaim: { claimName: demewalk-db }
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
          args: ["worker", "--connect", "tcp/demewalk-router:7447", "--processes", "1"]
          resources: { requests: { cpu: "1" }, limits: { cpu: "1" } }
