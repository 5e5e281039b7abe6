apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ include "kiln.fullname" . }}-api
  labels:
    {{- include "kiln.labels" . | nindent 4 }}
    app.kubernetes.io/component: api
spec:
  replicas: {{ .Values.api.replicas }}
  selector:
    matchLabels:
      {{- include "kiln.selectorLabels" (list . "api") | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "kiln.labels" . | nindent 8 }}
        app.kubernetes.io/component: api
      annotations:
        checksum/config: {{ include (print $.Template.BasePath "/configmap.yaml") . | sha256sum }}
        checksum/secret: {{ include (print $.Template.BasePath "/secret.yaml") . | sha256sum }}
        {{- with .Values.api.podAnnotations }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
    spec:
      serviceAccountName: {{ include "kiln.serviceAccountName" . }}
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      securityContext:
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
        runAsNonRoot: true
      # Stopping the API ends its job drivers; their jobs go back to the queue and resume.
      terminationGracePeriodSeconds: 30
      {{- if .Values.postgresql.enabled }}
      initContainers:
        - name: wait-for-database
          image: {{ .Values.postgresql.image }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          command:
            - sh
            - -c
            - until pg_isready -h {{ include "kiln.postgresqlName" . }} -p 5432; do sleep 2; done
          securityContext:
            allowPrivilegeEscalation: false
      {{- end }}
      containers:
        - name: api
          image: "{{ .Values.image.api }}:{{ include "kiln.imageTag" . }}"
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          command: ["kiln", "serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: {{ include "kiln.fullname" . }}
          env:
            {{- include "kiln.databaseEnv" . | nindent 12 }}
            - name: KILN_VIEWER_SECRET
              valueFrom:
                secretKeyRef:
                  name: {{ include "kiln.fullname" . }}
                  key: KILN_VIEWER_SECRET
            {{- include "kiln.rayTokenEnv" . | nindent 12 }}
            {{- with include "kiln.s3Env" . }}
            {{- . | nindent 12 }}
            {{- end }}
          readinessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 30
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 4
          resources:
            {{- toYaml .Values.api.resources | nindent 12 }}
          securityContext:
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: data
              mountPath: /var/lib/kiln
            - name: tmp
              mountPath: /tmp
      volumes:
        # KILN_DATA_DIR: scratch only here, as the database and the store are elsewhere.
        - name: data
          emptyDir: {}
        # The drivers' job configurations and Ray Client's session files.
        - name: tmp
          emptyDir: {}
      {{- with .Values.api.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.api.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.api.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
