# Grafana's Prometheus datasource; the dashboard refers to it by this uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: kiln-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s
