apiVersion: 1
providers:
  - name: mmgail
    folder: mmgail
    type: file
    disableDeletion: false
    options:
      path: /etc/grafana/dashboards/mmgail
