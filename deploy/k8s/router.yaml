# The shore router (zenohd). Config and certificates come from (README, "Deploy"):
#   kubectl create configmap propwatch-zenoh --from-file=deploy/zenoh/
#   kubectl create secret generic propwatch-tls-router --from-file=deploy/pki/router/
# One replica: a second router would need its own config to mesh with this one.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels: {app.kubernetes.io/name: propwatch, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: propwatch, app.kubernetes.io/component: router}
    spec:
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2  # the minor release of eclipse-zenoh in pyproject.toml
          args: ["-c", "/etc/propwatch/zenoh/router.json5"]
          ports:
            - {name: tls, containerPort: 7447, protocol: TCP}
            - {name: quic, containerPort: 7447, protocol: UDP}
          volumeMounts:
            - {name: zenoh, mountPath: /etc/propwatch/zenoh, readOnly: true}
            - {name: tls, mountPath: /etc/propwatch/tls, readOnly: true}
      volumes:
        - name: zenoh
          configMap: {name: propwatch-zenoh}
        - name: tls
          secret: {secretName: propwatch-tls-router}
---
# Vessels reach the router from the internet (its external name must be in the router's
# certificate: fleet_pki.py init --router-name); shore services by the name "router".
apiVersion: v1
kind: Service
metadata:
  name: router
  labels: {app.kubernetes.io/name: propwatch, app.kubernetes.io/component: router}
spec:
  type: LoadBalancer
  selector: {app.kubernetes.io/component: router}
  ports:
    - {name: tls, port: 7447, targetPort: 7447, protocol: TCP}
    - {name: quic, port: 7447, targetPort: 7447, protocol: UDP}
