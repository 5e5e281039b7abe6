{{- /*
The Ray cluster the stages run on (KubeRay, ray.io/v1). Every node runs Kiln's worker image,
since the stage tasks import pipeline/ and workers/. KubeRay writes each container's
`ray start` command from rayStartParams and names the head's Service <name>-head-svc, whose Jobs
API (port 8265, KILN_RAY_JOBS_ADDRESS) runs each job's driver on the cluster.
*/ -}}
{{- define "kiln.rayNodeEnv" -}}
- name: RAY_USAGE_STATS_ENABLED
  value: "0"
{{ include "kiln.rayTokenEnv" . }}
# The PodMonitor scrapes the nodes' metrics without the token.
- name: RAY_AUTH_SKIP_METRICS
  value: "1"
{{- with include "kiln.s3Env" . }}
{{ . }}
{{- end }}
{{- end }}
{{- define "kiln.rayNodeVolumes" -}}
- name: dshm
  emptyDir:
    medium: Memory
    sizeLimit: {{ .Values.ray.shmSize }}
- name: ray-tmp
  emptyDir: {}
{{- end }}
{{- define "kiln.rayNodeMounts" -}}
- name: dshm
  mountPath: /dev/shm
- name: ray-tmp
  mountPath: /tmp/ray
{{- end }}
{{- $tag := include "kiln.imageTag" . -}}
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: {{ include "kiln.rayClusterName" . }}
  labels:
    {{- include "kiln.labels" . | nindent 4 }}
    app.kubernetes.io/component: ray
spec:
  rayVersion: {{ .Values.ray.version | quote }}
  enableInTreeAutoscaling: {{ .Values.ray.autoscaler.enabled }}
  {{- if .Values.ray.autoscaler.enabled }}
  autoscalerOptions:
    upscalingMode: {{ .Values.ray.autoscaler.upscalingMode }}
    idleTimeoutSeconds: {{ .Values.ray.autoscaler.idleTimeoutSeconds }}
    imagePullPolicy: {{ .Values.image.pullPolicy }}
  {{- end }}
  headGroupSpec:
    serviceType: ClusterIP
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: {{ .Values.ray.head.numCpus | quote }}
      metrics-export-port: "8080"
    template:
      metadata:
        labels:
          {{- include "kiln.labels" . | nindent 10 }}
          app.kubernetes.io/component: ray-head
      spec:
        serviceAccountName: {{ include "kiln.serviceAccountName" . }}
        {{- with .Values.imagePullSecrets }}
        imagePullSecrets:
          {{- toYaml . | nindent 10 }}
        {{- end }}
        containers:
          - name: ray-head
            image: "{{ .Values.image.worker }}:{{ $tag }}"
            imagePullPolicy: {{ .Values.image.pullPolicy }}
            ports:
              - name: gcs-server
                containerPort: 6379
              - name: dashboard
                containerPort: 8265
              - name: client
                containerPort: 10001
              - name: metrics
                containerPort: 8080
            envFrom:
              - configMapRef:
                  name: {{ include "kiln.fullname" . }}
            env:
              {{- include "kiln.rayNodeEnv" . | nindent 14 }}
            resources:
              {{- toYaml .Values.ray.head.resources | nindent 14 }}
            volumeMounts:
              {{- include "kiln.rayNodeMounts" . | nindent 14 }}
        volumes:
          {{- include "kiln.rayNodeVolumes" . | nindent 10 }}
        {{- with .Values.ray.head.nodeSelector }}
        nodeSelector:
          {{- toYaml . | nindent 10 }}
        {{- end }}
        {{- with .Values.ray.head.tolerations }}
        tolerations:
          {{- toYaml . | nindent 10 }}
        {{- end }}
  workerGroupSpecs:
    {{- range $group := list "cpu" "gpu" }}
    {{- $spec := ternary $.Values.ray.cpuWorkers $.Values.ray.gpuWorkers (eq $group "cpu") }}
    {{- if $spec.enabled }}
    - groupName: {{ $group }}
      replicas: {{ $spec.replicas }}
      minReplicas: {{ $spec.minReplicas }}
      maxReplicas: {{ $spec.maxReplicas }}
      rayStartParams:
        metrics-export-port: "8080"
      template:
        metadata:
          labels:
            {{- include "kiln.labels" $ | nindent 12 }}
            app.kubernetes.io/component: ray-worker-{{ $group }}
        spec:
          serviceAccountName: {{ include "kiln.serviceAccountName" $ }}
          {{- with $.Values.imagePullSecrets }}
          imagePullSecrets:
            {{- toYaml . | nindent 12 }}
          {{- end }}
          containers:
            - name: ray-worker
              image: "{{ ternary $.Values.image.worker $.Values.image.workerCuda (eq $group "cpu") }}:{{ $tag }}"
              imagePullPolicy: {{ $.Values.image.pullPolicy }}
              ports:
                - name: metrics
                  containerPort: 8080
              envFrom:
                - configMapRef:
                    name: {{ include "kiln.fullname" $ }}
              env:
                {{- include "kiln.rayNodeEnv" $ | nindent 16 }}
              resources:
                {{- if eq $group "gpu" }}
                {{- $gpus := dict "nvidia.com/gpu" $spec.gpus }}
                requests:
                  {{- toYaml (merge (deepCopy $gpus) ($spec.resources.requests | default dict)) | nindent 18 }}
                limits:
                  {{- toYaml (merge (deepCopy $gpus) ($spec.resources.limits | default dict)) | nindent 18 }}
                {{- else }}
                {{- toYaml $spec.resources | nindent 16 }}
                {{- end }}
              volumeMounts:
                {{- include "kiln.rayNodeMounts" $ | nindent 16 }}
          volumes:
            {{- include "kiln.rayNodeVolumes" $ | nindent 12 }}
          {{- with $spec.nodeSelector }}
          nodeSelector:
            {{- toYaml . | nindent 12 }}
          {{- end }}
          {{- with $spec.tolerations }}
          tolerations:
            {{- toYaml . | nindent 12 }}
          {{- end }}
    {{- end }}
    {{- end }}
