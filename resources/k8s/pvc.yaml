# The shared volume of the Kubernetes deployment: artifact store (SWEET_HOME=/data/sweet) and local model
# weights (/data/weights/...), mounted at /data in the user-code pod and in every step pod.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sweet-data
  namespace: sweet
spec:
  accessModes: ["ReadWriteMany"]  # steps on different nodes read and write the same store
  resources:
    requests:
      storage: 500Gi  # FLUX.1-Kontext-dev ~32 GB + Wan2.2 TI2V 5B ~20 GB + the paper profile's episodes and checkpoints
