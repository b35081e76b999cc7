# A Dask scheduler, N workers and a build job sharing the repository's data/ folder (bind-mounted at the
# same path in every container, so source maps and the dataset resolve identically everywhere).
#   docker compose -f docker/compose.yaml up -d scheduler worker --scale worker=8
#   WORKFLOW=workflows/paper.yaml DATASET=paper docker compose -f docker/compose.yaml run --rm build
# The demo workflow's forest map is written into data/fixtures by the build job when missing.
services:
  scheduler:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    ports: ["127.0.0.1:8787:8787"]
  worker:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--memory-limit", "4GiB"]
    # Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536, which freezes glibc's mmap threshold at 128 KiB: the stages'
    # arrays above it would be mapped and page-faulted anew each time (README, "Running on a cluster")
    environment: {MALLOC_MMAP_THRESHOLD_: "33554432"}
    depends_on: [scheduler]
    volumes: ["../data:/opt/allocgen/data"]
  build:
    build: {context: .., dockerfile: docker/Dockerfile}
    command:
      - sh
      - -c
      - >-
        { [ -f data/fixtures/falcon_forest_fixture/falcon_forest_fixture.pcd ] || python tests/fixtures/make_fixtures.py data/fixtures; }
        && allocgen build "$${WORKFLOW:-workflows/demo.yaml}" --scheduler tcp://scheduler:8786 --insecure --out "data/$${DATASET:-demo}"
    environment: ["WORKFLOW", "DATASET"]
    depends_on: [scheduler, worker]
    volumes: ["../data:/opt/allocgen/data"]
