{{- /*
One Secret for what the chart generates or is given inline: the database URL, the viewer
secret, Ray's token, the S3 keys and the bundled servers' passwords. Generated values are read
back from the installed Secret (lookup), so upgrades keep them.
*/ -}}
{{- $name := include "kiln.fullname" . }}
{{- $old := dict }}
{{- with lookup "v1" "Secret" .Release.Namespace $name }}
{{- $old = .data | default dict }}
{{- end }}
{{- $rayToken := .Values.ray.authToken | default (get $old "RAY_AUTH_TOKEN" | b64dec) | default (randAlphaNum 48) }}
{{- $viewer := .Values.kiln.viewerSecret | default (get $old "KILN_VIEWER_SECRET" | b64dec) | default (randAlphaNum 48) }}
apiVersion: v1
kind: Secret
metadata:
  name: {{ $name }}
  labels:
    {{- include "kiln.labels" . | nindent 4 }}
type: Opaque
stringData:
  KILN_VIEWER_SECRET: {{ $viewer | quote }}
  RAY_AUTH_TOKEN: {{ $rayToken | quote }}
  {{- if .Values.postgresql.enabled }}
  {{- $pg := .Values.postgresql.auth }}
  {{- $password := $pg.password | default (get $old "POSTGRES_PASSWORD" | b64dec) | default (randAlphaNum 32) }}
  POSTGRES_PASSWORD: {{ $password | quote }}
  KILN_DATABASE_URL: {{ printf "postgresql+psycopg://%s:%s@%s:5432/%s" (urlquery $pg.username) (urlquery $password) (include "kiln.postgresqlName" .) $pg.database | quote }}
  {{- else if not .Values.database.existingSecret }}
  KILN_DATABASE_URL: {{ required "set database.url or database.existingSecret (or postgresql.enabled=true): KILN_ENVIRONMENT=production needs a database" .Values.database.url | quote }}
  {{- end }}
  {{- if .Values.minio.enabled }}
  {{- $password := .Values.minio.rootPassword | default (get $old "MINIO_ROOT_PASSWORD" | b64dec) | default (randAlphaNum 40) }}
  MINIO_ROOT_USER: {{ .Values.minio.rootUser | quote }}
  MINIO_ROOT_PASSWORD: {{ $password | quote }}
  AWS_ACCESS_KEY_ID: {{ .Values.minio.rootUser | quote }}
  AWS_SECRET_ACCESS_KEY: {{ $password | quote }}
  {{- else if and (not .Values.s3.existingSecret) .Values.s3.accessKeyId }}
  AWS_ACCESS_KEY_ID: {{ .Values.s3.accessKeyId | quote }}
  AWS_SECRET_ACCESS_KEY: {{ required "s3.secretAccessKey goes with s3.accessKeyId" .Values.s3.secretAccessKey | quote }}
  {{- end }}
