# The proxy's nginx configuration: deploy/nginx/microswim.conf for the cluster (the `location`
# block is the same; .ci/lint-deploy.sh checks it). The replicas are the StatefulSet's stable
# names, re-resolved every 5 s (`resolve`, nginx >= 1.27.3), so a restarted pod's new address is
# picked up; a replica that is not ready is out of DNS and out of the ring.
apiVersion: v1
kind: ConfigMap
metadata:
  name: microswim-proxy
  labels:
    app.kubernetes.io/name: microswim-proxy
data:
  default.conf: |
    resolver kube-dns.kube-system.svc.cluster.local valid=5s ipv6=off;

    map $uri $microswim_session {
        "~^/v1/sessions/(?<sid>[0-9A-Fa-f-]{36})(/|$)" $sid;
        default $request_id;
    }

    map $http_upgrade $microswim_connection {
        default upgrade;
        "" "";
    }

    upstream microswim {
        zone microswim 64k;
        hash $microswim_session consistent;
        server microswim-0.microswim-replicas.microswim.svc.cluster.local:8080 resolve max_fails=1 fail_timeout=10s;
        server microswim-1.microswim-replicas.microswim.svc.cluster.local:8080 resolve max_fails=1 fail_timeout=10s;
        server microswim-2.microswim-replicas.microswim.svc.cluster.local:8080 resolve max_fails=1 fail_timeout=10s;
        keepalive 32;
    }

    server {
        listen 8080;
        client_max_body_size 8m;
        client_body_buffer_size 1m;

        location = /proxy-healthz {
            access_log off;
            return 200 "ok\n";
        }

        location / {
            proxy_pass http://microswim;
            proxy_http_version 1.1;
            proxy_set_header Upgrade $http_upgrade;
            proxy_set_header Connection $microswim_connection;
            proxy_set_header Host $host;
            proxy_set_header X-Forwarded-For $proxy_add_x_forwarded_for;
            proxy_set_header X-Request-Id $request_id;
            proxy_next_upstream error timeout;
            proxy_next_upstream_tries 3;
            proxy_connect_timeout 1s;
            proxy_read_timeout 1h;
            proxy_send_timeout 1h;
            proxy_buffering off;
        }
    }
