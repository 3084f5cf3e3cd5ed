# Scraping motiond (deploy/README.md, "Prometheus"); `promtool check config` passes.
# The rules name the job `motiond`: keep that name whichever way the daemons are found.
global:
  scrape_interval: 15s
  evaluation_interval: 30s

rule_files:
  - motiond-rules.yml

scrape_configs:
  - job_name: motiond
    # Kubernetes (deploy/k8s): the headless Services resolve to every pod's
    # address. (Clusters whose Prometheus discovers pods by their
    # prometheus.io/scrape annotations need none of this: the pods carry them.)
    dns_sd_configs:
      - names:
          - motiond.default.svc.cluster.local
          - motiond-kafka.default.svc.cluster.local
        type: A
        port: 9108
    # Hosts with the systemd unit instead:
    # static_configs:
    #   - targets: ["motion-host-1:9108", "motion-host-2:9108"]
