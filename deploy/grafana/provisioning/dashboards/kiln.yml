# Loads the dashboards in /etc/grafana/dashboards (deploy/grafana/dashboards) into the
# "Kiln" folder; edits made in Grafana are not kept, the JSON files are the source.
apiVersion: 1
providers:
  - name: kiln
    folder: Kiln
    type: file
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards
