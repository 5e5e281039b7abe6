{{- $endpoint := include "kiln.s3EndpointUrl" . }}
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "kiln.fullname" . }}
  labels:
    {{- include "kiln.labels" . | nindent 4 }}
data:
  KILN_ENVIRONMENT: {{ .Values.kiln.environment | quote }}
  KILN_STORE_URL: {{ include "kiln.storeUrl" . | quote }}
  KILN_RAY_JOBS_ADDRESS: {{ include "kiln.rayJobsAddress" . | quote }}
  KILN_DATA_DIR: /var/lib/kiln
  KILN_MAX_CONCURRENT_JOBS: {{ .Values.kiln.maxConcurrentJobs | quote }}
  {{- with .Values.kiln.maxFileBytes }}
  KILN_MAX_FILE_BYTES: {{ int64 . | quote }}
  {{- end }}
  {{- with .Values.kiln.maxUploadBytes }}
  KILN_MAX_UPLOAD_BYTES: {{ int64 . | quote }}
  {{- end }}
  {{- with .Values.kiln.maxImages }}
  KILN_MAX_IMAGES: {{ int64 . | quote }}
  {{- end }}
  {{- with .Values.kiln.heartbeatTimeoutS }}
  KILN_HEARTBEAT_TIMEOUT_S: {{ . | quote }}
  {{- end }}
  {{- if $endpoint }}
  KILN_S3_ENDPOINT_URL: {{ $endpoint | quote }}
  {{- end }}
  AWS_DEFAULT_REGION: {{ .Values.s3.region | quote }}
