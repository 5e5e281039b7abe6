apiVersion: v1
kind: Service
metadata:
  name: {{ include "kiln.fullname" . }}-api
  labels:
    {{- include "kiln.labels" . | nindent 4 }}
    app.kubernetes.io/component: api
spec:
  type: {{ .Values.api.service.type }}
  selector:
    {{- include "kiln.selectorLabels" (list . "api") | nindent 4 }}
  ports:
    - name: http
      port: {{ .Values.api.service.port }}
      targetPort: http
      protocol: TCP
