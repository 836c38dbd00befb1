# Values for Dagster's Helm chart (`helm install dagster dagster/dagster -n sweet -f values.yaml`), chart
# version matching dagster 1.13.27. One user-code deployment serves assets.definitions:defs from the
# image built by resources/k8s/Dockerfile; runs are launched as Kubernetes Jobs (K8sRunLauncher) and each
# step as a Job of its own (the k8s executor chosen in sweet.toml). tests/test_operations.py checks that
# this file, sweet.toml and pvc.yaml agree (volume, mount path, namespace, module).
dagster-user-deployments:
  enabled: true
  deployments:
    - name: sweet-pipeline
      image:
        repository: registry.example.com/sweet-pipeline  # your registry
        tag: latest
        pullPolicy: IfNotPresent
      dagsterApiGrpcArgs: ["--module-name", "assets.definitions", "--attribute", "defs"]
      port: 3030
      env:
        - name: SWEET_PROFILE
          value: paper
        - name: SWEET_CONFIG
          value: /opt/sweet/resources/k8s/sweet.toml
        - name: SWEET_HOME
          value: /data/sweet
        - name: MUJOCO_GL
          value: egl
      volumes:
        - name: sweet-data
          persistentVolumeClaim:
            claimName: sweet-data
      volumeMounts:
        - name: sweet-data
          mountPath: /data
      includeConfigInLaunchedRuns:
        enabled: true  # run and step pods get the same env, volumes and mounts
runLauncher:
  type: K8sRunLauncher
  config:
    k8sRunLauncher:
      jobNamespace: sweet
      loadInclusterConfig: true
dagsterDaemon:
  enabled: true  # schedules (weekly_retraining), sensors (sweet_automation, sweet_recordings), run queue
  runCoordinator:
    enabled: true
    type: QueuedRunCoordinator
    config:
      queuedRunCoordinator:
        maxConcurrentRuns: 8
postgresql:
  enabled: true  # run, event and schedule storage for every pod (the local default is SQLite)
