# Kiln's Helm chart. Needs the KubeRay operator (the RayCluster CRD, ray.io/v1) in the cluster;
# the ServiceMonitor and PodMonitor need the Prometheus operator. deploy/README.md is the
# operator's guide.
#
# The defaults bundle a single-replica PostgreSQL and MinIO, so `helm install` alone gives a
# working service; for production point `database` and `s3` at managed services and set
# `postgresql.enabled` and `minio.enabled` to false.

nameOverride: ""
fullnameOverride: ""

# The three images deploy/Dockerfile builds (targets api, worker, worker-cuda). They must come
# from one build: Ray Client and the Ray cluster need the same Ray and Python versions.
image:
  api: kiln-api
  worker: kiln-worker
  workerCuda: kiln-worker-cuda
  # Defaults to the chart's appVersion.
  tag: ""
  pullPolicy: IfNotPresent
imagePullSecrets: []

serviceAccount:
  create: true
  # Defaults to the release's full name.
  name: ""
  # E.g. eks.amazonaws.com/role-arn for S3 access without keys (IRSA).
  annotations: {}

# Service settings, passed to the API as KILN_* variables (services/settings.py).
kiln:
  # KILN_ENVIRONMENT; production refuses to start without a database URL and a store URL.
  environment: production
  # KILN_MAX_CONCURRENT_JOBS: job drivers per API replica (each a process in the API pod).
  maxConcurrentJobs: 2
  # KILN_MAX_FILE_BYTES, KILN_MAX_UPLOAD_BYTES, KILN_MAX_IMAGES, KILN_HEARTBEAT_TIMEOUT_S:
  # left out when null, so the service's own defaults apply.
  maxFileBytes: null
  maxUploadBytes: null
  maxImages: null
  heartbeatTimeoutS: null
  # KILN_VIEWER_SECRET signs viewer links; every replica needs the same one. Empty: one is
  # generated at install and kept across upgrades.
  viewerSecret: ""

api:
  replicas: 1
  # The API pod also runs the job drivers (python -m workers.job_process, one per running
  # job): they hold a job's configuration, talk to Ray and write its report.
  resources:
    requests:
      cpu: "1"
      memory: 2Gi
    limits:
      memory: 6Gi
  podAnnotations: {}
  nodeSelector: {}
  tolerations: []
  affinity: {}
  service:
    type: ClusterIP
    port: 8000

ingress:
  enabled: false
  # E.g. nginx; empty leaves the cluster's default class.
  className: ""
  annotations:
    # Chunked uploads send up to 64 MiB per request (8 MiB by default), multipart photos up
    # to KILN_MAX_FILE_BYTES (100 MiB); ingress-nginx refuses more than 1 MiB unless told.
    nginx.ingress.kubernetes.io/proxy-body-size: "128m"
  hosts:
    - host: kiln.local
      paths:
        - path: /
          pathType: Prefix
  # E.g. [{secretName: kiln-tls, hosts: [kiln.local]}]
  tls: []

# The job database. With postgresql.enabled the bundled server is used and these are
# ignored; otherwise give the SQLAlchemy URL, or a Secret holding it.
database:
  # postgresql+psycopg://USER:PASSWORD@HOST:5432/DB
  url: ""
  existingSecret: ""
  existingSecretKey: KILN_DATABASE_URL

postgresql:
  enabled: true
  image: postgres:17-alpine
  auth:
    username: kiln
    database: kiln
    # Empty: generated at install and kept across upgrades.
    password: ""
  persistence:
    size: 10Gi
    # Empty: the cluster's default StorageClass.
    storageClass: ""
  resources:
    requests:
      cpu: 250m
      memory: 512Mi
    limits:
      memory: 1Gi

# The artifact store (KILN_STORE_URL=s3://bucket/prefix). With minio.enabled the bundled MinIO
# is the endpoint and its root credentials are the keys.
s3:
  bucket: kiln
  prefix: ""
  # KILN_S3_ENDPOINT_URL for a self-hosted S3 (MinIO, Ceph); empty for AWS.
  endpointUrl: ""
  region: us-east-1
  # Keys, or a Secret with AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY; neither: boto3's
  # default chain (e.g. IRSA through serviceAccount.annotations).
  accessKeyId: ""
  secretAccessKey: ""
  existingSecret: ""

minio:
  enabled: true
  image: quay.io/minio/minio:RELEASE.2025-04-22T22-12-26Z
  # Creates the bucket after install and upgrade (a Helm hook Job).
  mcImage: quay.io/minio/mc:RELEASE.2025-04-16T18-13-26Z
  rootUser: kiln
  # Empty: generated at install and kept across upgrades.
  rootPassword: ""
  persistence:
    size: 50Gi
    storageClass: ""
  resources:
    requests:
      cpu: 250m
      memory: 512Mi
    limits:
      memory: 2Gi

# The KubeRay RayCluster the job drivers send their stages to (through Ray Client on the
# head's port 10001).
ray:
  # Must equal RAY_VERSION in deploy/Dockerfile, the Ray inside the images.
  version: "2.61.0"
  # Shared memory for Ray's object store on every node (an in-memory emptyDir).
  shmSize: 2Gi
  # RAY_AUTH_TOKEN: Ray authenticates every connection to the cluster (the API's Jobs API
  # client, the nodes) with it. Empty: one is generated at install and kept across upgrades.
  authToken: ""
  head:
    # CPUs the head offers to tasks; "0" keeps the stages on the worker groups.
    numCpus: "0"
    resources:
      requests:
        cpu: "1"
        memory: 4Gi
      limits:
        memory: 4Gi
    nodeSelector: {}
    tolerations: []
  # The Ray autoscaler (enableInTreeAutoscaling): worker groups grow to maxReplicas while
  # tasks wait for resources and shrink to minReplicas when idle.
  autoscaler:
    enabled: true
    idleTimeoutSeconds: 300
    # Default, Aggressive or Conservative.
    upscalingMode: Default
  cpuWorkers:
    enabled: true
    replicas: 1
    minReplicas: 1
    maxReplicas: 4
    # Ray offers the container's CPU and memory limits to tasks.
    resources:
      requests:
        cpu: "4"
        memory: 16Gi
      limits:
        cpu: "4"
        memory: 16Gi
    nodeSelector: {}
    tolerations: []
  gpuWorkers:
    enabled: false
    replicas: 0
    minReplicas: 0
    maxReplicas: 2
    # NVIDIA GPUs per worker pod (nvidia.com/gpu; needs the NVIDIA device plugin).
    gpus: 1
    resources:
      requests:
        cpu: "8"
        memory: 32Gi
      limits:
        cpu: "8"
        memory: 32Gi
    nodeSelector: {}
    tolerations:
      - key: nvidia.com/gpu
        operator: Exists
        effect: NoSchedule

metrics:
  # A ServiceMonitor for the API's /metrics and a PodMonitor for every Ray node's metrics
  # port (monitoring.coreos.com/v1, the Prometheus operator).
  serviceMonitor:
    enabled: false
    interval: 30s
    # Labels your Prometheus selects monitors by, e.g. {release: kube-prometheus-stack}.
    labels: {}
