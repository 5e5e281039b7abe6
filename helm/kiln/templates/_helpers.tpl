{{/* Names, labels and the settings several templates share. */}}

{{- define "kiln.name" -}}
{{- default .Chart.Name .Values.nameOverride | trunc 63 | trimSuffix "-" }}
{{- end }}

{{- define "kiln.fullname" -}}
{{- if .Values.fullnameOverride }}
{{- .Values.fullnameOverride | trunc 63 | trimSuffix "-" }}
{{- else }}
{{- $name := default .Chart.Name .Values.nameOverride }}
{{- if contains $name .Release.Name }}
{{- .Release.Name | trunc 63 | trimSuffix "-" }}
{{- else }}
{{- printf "%s-%s" .Release.Name $name | trunc 63 | trimSuffix "-" }}
{{- end }}
{{- end }}
{{- end }}

{{- define "kiln.labels" -}}
helm.sh/chart: {{ printf "%s-%s" .Chart.Name .Chart.Version | replace "+" "_" }}
app.kubernetes.io/name: {{ include "kiln.name" . }}
app.kubernetes.io/instance: {{ .Release.Name }}
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .Release.Service }}
{{- end }}

{{/* Selector labels of one component: include with (list $ "api"). */}}
{{- define "kiln.selectorLabels" -}}
{{- $root := index . 0 -}}
app.kubernetes.io/name: {{ include "kiln.name" $root }}
app.kubernetes.io/instance: {{ $root.Release.Name }}
app.kubernetes.io/component: {{ index . 1 }}
{{- end }}

{{- define "kiln.serviceAccountName" -}}
{{- if .Values.serviceAccount.create }}
{{- default (include "kiln.fullname" .) .Values.serviceAccount.name }}
{{- else }}
{{- default "default" .Values.serviceAccount.name }}
{{- end }}
{{- end }}

{{- define "kiln.imageTag" -}}
{{- default .Chart.AppVersion .Values.image.tag }}
{{- end }}

{{/* KubeRay names the head's Service <cluster name>-head-svc. */}}
{{- define "kiln.rayClusterName" -}}
{{- printf "%s-ray" (include "kiln.fullname" .) | trunc 50 | trimSuffix "-" }}
{{- end }}

{{/* The head's Ray Jobs API (the dashboard's port): the dispatcher submits drivers there. */}}
{{- define "kiln.rayJobsAddress" -}}
{{- printf "http://%s-head-svc.%s.svc:8265" (include "kiln.rayClusterName" .) .Release.Namespace }}
{{- end }}

{{/* Ray's token, from the chart's Secret: the API and every Ray node hold the same one. */}}
{{- define "kiln.rayTokenEnv" -}}
- name: RAY_AUTH_TOKEN
  valueFrom:
    secretKeyRef:
      name: {{ include "kiln.fullname" . }}
      key: RAY_AUTH_TOKEN
{{- end }}

{{- define "kiln.postgresqlName" -}}
{{- printf "%s-postgresql" (include "kiln.fullname" .) | trunc 63 | trimSuffix "-" }}
{{- end }}

{{- define "kiln.minioName" -}}
{{- printf "%s-minio" (include "kiln.fullname" .) | trunc 63 | trimSuffix "-" }}
{{- end }}

{{- define "kiln.storeUrl" -}}
{{- $prefix := trimAll "/" .Values.s3.prefix }}
{{- if $prefix }}
{{- printf "s3://%s/%s" .Values.s3.bucket $prefix }}
{{- else }}
{{- printf "s3://%s" .Values.s3.bucket }}
{{- end }}
{{- end }}

{{- define "kiln.s3EndpointUrl" -}}
{{- if .Values.minio.enabled }}
{{- printf "http://%s:9000" (include "kiln.minioName" .) }}
{{- else }}
{{- .Values.s3.endpointUrl }}
{{- end }}
{{- end }}

{{/* The Secret holding the S3 keys, or nothing (boto3's default chain). */}}
{{- define "kiln.s3SecretName" -}}
{{- if .Values.minio.enabled }}
{{- include "kiln.fullname" . }}
{{- else if .Values.s3.existingSecret }}
{{- .Values.s3.existingSecret }}
{{- else if .Values.s3.accessKeyId }}
{{- include "kiln.fullname" . }}
{{- end }}
{{- end }}

{{/* What every Kiln container needs to reach the artifact store (API, drivers, stages). */}}
{{- define "kiln.s3Env" -}}
{{- $secret := include "kiln.s3SecretName" . }}
{{- if $secret -}}
- name: AWS_ACCESS_KEY_ID
  valueFrom:
    secretKeyRef:
      name: {{ $secret }}
      key: AWS_ACCESS_KEY_ID
- name: AWS_SECRET_ACCESS_KEY
  valueFrom:
    secretKeyRef:
      name: {{ $secret }}
      key: AWS_SECRET_ACCESS_KEY
{{- end }}
{{- end }}

{{- define "kiln.databaseEnv" -}}
- name: KILN_DATABASE_URL
  valueFrom:
    secretKeyRef:
{{- if and (not .Values.postgresql.enabled) .Values.database.existingSecret }}
      name: {{ .Values.database.existingSecret }}
      key: {{ .Values.database.existingSecretKey }}
{{- else }}
      name: {{ include "kiln.fullname" . }}
      key: KILN_DATABASE_URL
{{- end }}
{{- end }}
