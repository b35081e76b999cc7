# A Dask scheduler, N workers and a build job sharing one data volume.
#   docker compose -f docker/compose.yaml up --scale worker=8
# The build job runs `allocgen build` against the scheduler; the dataset lands in the `data` volume.
services:
  scheduler:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    ports: ["127.0.0.1:8787:8787"]
  worker:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--memory-limit", "4GiB"]
    depends_on: [scheduler]
    volumes: ["data:/data"]
  build:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["allocgen", "build", "${WORKFLOW:-workflows/demo.yaml}", "--scheduler", "tcp://scheduler:8786", "--out", "/data/${DATASET:-demo}"]
    depends_on: [scheduler, worker]
    volumes: ["data:/data"]
volumes:
  data: {}
