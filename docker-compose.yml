# A Zenoh router, belief servers and the simulated robot (docs/DEPLOYMENT.md). Everything is configured by
# environment: CLASP_* for the server (server/settings.py), CLASP_SIM_* for the robot, ZENOH_CONFIG for a Zenoh
# config file (TLS, access control). Validated in tests/deploy/test_compose.py against the Compose Specification
# schema, which also runs these commands as plain subprocesses (no Docker engine on the CI machines). With
# `-f deploy/zenoh/compose.acl.yml` after this file, every session logs in and robots cannot act as servers.
name: clasp

x-server: &server
  build:
    context: .
    args:
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
  image: clasp-belief:latest
  command: ["serve"]
  depends_on:
    zenoh:
      condition: service_started
  healthcheck:
    test: ["CMD", "python", "-m", "server.probe"]
    interval: 10s
    timeout: 5s
    start_period: 180s
    retries: 3
  restart: unless-stopped

x-server-env: &server-env
  CLASP_HOST: 0.0.0.0
  CLASP_PORT: "8000"
  CLASP_STATE_DIR: /var/lib/clasp
  CLASP_MODELS: ${CLASP_MODELS:-}
  CLASP_DEVICE: ${CLASP_DEVICE:-cpu}
  CLASP_TORCH_THREADS: ${CLASP_TORCH_THREADS:-}
  CLASP_ZENOH_MODE: ${CLASP_ZENOH_MODE:-peer}
  CLASP_ZENOH_LISTEN: ${CLASP_ZENOH_LISTEN-tcp/0.0.0.0:7447}
  CLASP_ZENOH_CONNECT: ${CLASP_ZENOH_CONNECT:-tcp/zenoh:7447}
  CLASP_ZENOH_PREFIX: ${CLASP_ZENOH_PREFIX:-clasp}
  CLASP_API_TOKEN: ${CLASP_API_TOKEN:-}
  CLASP_SSL_CERTFILE: ${CLASP_SSL_CERTFILE:-}
  CLASP_SSL_KEYFILE: ${CLASP_SSL_KEYFILE:-}
  CLASP_LOG_LEVEL: ${CLASP_LOG_LEVEL:-info}
  ZENOH_CONFIG: ${ZENOH_CONFIG:-}

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "7447:7447"

  server:
    <<: *server
    environment:
      <<: *server-env
      CLASP_PUBLIC_URL: ${CLASP_PUBLIC_SCHEME:-http}://server:8000
    ports:
      - "8000:8000"
    volumes:
      - clasp-state:/var/lib/clasp

  # a second server on the same Zenoh network (`docker compose --profile scale up`); copy it for more, each with
  # its own state volume: a state directory belongs to exactly one server (the store locks it)
  server-2:
    <<: *server
    profiles: ["scale"]
    environment:
      <<: *server-env
      CLASP_PUBLIC_URL: ${CLASP_PUBLIC_SCHEME:-http}://server-2:8000
    ports:
      - "8001:8000"
    volumes:
      - clasp-state-2:/var/lib/clasp

  sim:
    image: clasp-belief:latest
    command:
      - sim
      - --scene=${CLASP_SIM_SCENE:-deep_box}
      - --zenoh-connect=${CLASP_SIM_ZENOH_CONNECT:-tcp/zenoh:7447}
      - --model=${CLASP_SIM_MODEL:-}
      - --particles=${CLASP_SIM_PARTICLES:-100}
      - --max-observations=${CLASP_SIM_MAX_OBSERVATIONS:-5}
      - --strategy=${CLASP_SIM_STRATEGY:-ig}
      - --output=/home/clasp/out
    environment:
      CLASP_ZENOH_PREFIX: ${CLASP_ZENOH_PREFIX:-clasp}
      ZENOH_CONFIG: ${ZENOH_CONFIG:-}
    healthcheck:
      disable: true  # the image's healthcheck asks a server's /readyz; the robot serves none
    depends_on:
      zenoh:
        condition: service_started
      server:
        condition: service_healthy

volumes:
  clasp-state:
  clasp-state-2:
