# pds as containers: a Zenoh router that every other part connects to, one robot's controller
# (MuJoCo backend), the REST API with the web dashboard, the meshcat visualiser, and an example
# perturbation client that pushes the robot once. README.md, "Deploy with docker-compose", says
# how to make the secrets, start, stop, read the logs and run more robots
# (docker-compose.robots.yml).
#
# Ports, published on ${PDS_BIND:-127.0.0.1} of the host (set PDS_BIND=0.0.0.0 to reach them
# from other machines):
#   ${PDS_API_PORT:-8000}    the API and the dashboard (http://HOST:8000/ui/, docs at /docs)
#   ${PDS_VIZ_PORT:-7000}    the meshcat 3-D view (http://HOST:7000/static/), embedded by the
#                            dashboard
#   ${PDS_ZENOH_PORT:-7447}  the Zenoh router, for clients outside compose (pds perturb, pds
#                            state, Python clients), each with its own role's credentials
# Inside, the parts reach one another on the compose network: the router at tcp/router:7447.
#
# Configuration, from the environment or docker/.env (defaults after ":-"):
#   PDS_ROBOT=arm1  PDS_ROBOT_MODEL=iiwa14  PDS_TASK=examples/tasks/linear_conservative.yaml
#   PDS_PERTURBATION=examples/perturbations/push_then_release.yaml
#   PDS_API_TOKEN   the API's bearer token; unset, the API makes one and prints it in its log
#   PDS_PUBLIC_HOST the host name a browser reaches this machine by (the dashboard embeds the
#                   3-D view from http://PDS_PUBLIC_HOST:PDS_VIZ_PORT/static/)
#   PDS_UID         the uid the containers run as (10001, the image's); the secrets are 0600
#                   files that this uid must own
#   PDS_EXTRAS      the pds extras in the image (server; server,panda for --robot-model panda;
#                   server,learn for the API's learning jobs)
#   PDS_IMAGE       the image's name (pds:local)
#
# Credentials never enter the image: each part gets its own role's file from ./secrets/ (made
# by `pds credentials docker/secrets --robot arm1`, with a --robot for each robot you run),
# mounted read-only at /run/secrets/. Each robot's controller has its own,
# controller-<robot>.json, which the router grants that robot's keys only.

x-pds: &pds
  image: ${PDS_IMAGE:-pds:local}
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      PDS_EXTRAS: ${PDS_EXTRAS:-server}
  # docker-init as PID 1: SIGTERM reaches pds (Python ignores it as PID 1 without a handler)
  # and exited children are reaped.
  init: true
  user: "${PDS_UID:-10001}:0"
  restart: unless-stopped
  networks: [pds]

services:
  router:
    <<: *pds
    # Authenticates every session against the deployment's dictionary and applies the
    # access-control rules (docs/security.md). Ready when it logs "pds router: routing".
    # Health: the image's probe, a TCP connection to 7447.
    command:
      - router
      - --listen
      - tcp/0.0.0.0:7447
      - --zenoh-credentials
      - /run/secrets/router.json
    secrets:
      - source: router
        target: router.json
      - source: dictionary
        target: dictionary.txt
    ports:
      - "${PDS_BIND:-127.0.0.1}:${PDS_ZENOH_PORT:-7447}:7447"

  controller:
    <<: *pds
    # One robot's 1 kHz loop. It connects to the router and retries until the router is
    # there. Without root or CAP_SYS_NICE in the container it runs on the ordinary scheduler
    # (and says so). It writes its pacing figures to the run-log volume when it stops.
    command:
      - controller
      - --robot
      - ${PDS_ROBOT:-arm1}
      - --robot-model
      - ${PDS_ROBOT_MODEL:-iiwa14}
      - --task
      - ${PDS_TASK:-examples/tasks/linear_conservative.yaml}
      - --connect
      - tcp/router:7447
      - --zenoh-credentials
      - /run/secrets/controller.json
      - --timing-out
      - /runs/${PDS_ROBOT:-arm1}-timing.json
    secrets:
      # The controller's credentials file names the dictionary (pds credentials writes it so,
      # and a controller refuses to start without it); drop this once controllers behind the
      # router no longer check their peers themselves.
      - source: dictionary
        target: dictionary.txt
      # For the healthcheck only: the observer may read state and nothing more.
      - source: observer
        target: observer.json
    volumes:
      - runs:/runs
      # The robot's own controller credentials (controller-<robot>.json), which the router
      # grants that robot's keys only. A read-only bind mount rather than a secret: a robot of
      # docker-compose.robots.yml extends this service, and compose merges volumes by their
      # path in the container (the robot's file replaces this one) but docker-compose 1.29
      # merges secrets by name (this robot's would be added to every other robot's).
      # The long syntax: a missing file is an error, not an empty folder made in its place.
      - type: bind
        source: ./secrets/controller-${PDS_ROBOT:-arm1}.json
        target: /run/secrets/controller.json
        read_only: true
    # No depends_on: it retries until the router is there, and compose cannot extend a service
    # that has one (docker-compose.robots.yml extends this one, a controller per robot).
    # Healthy when one of its state frames reaches the router and comes back to a reader:
    # the loop runs and publishes (about 0.5 s of CPU a probe).
    healthcheck:
      test:
        - CMD
        - pds
        - state
        - --robot
        - ${PDS_ROBOT:-arm1}
        - --connect
        - tcp/router:7447
        - --count
        - "1"
        - --zenoh-credentials
        - /run/secrets/observer.json
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s

  api:
    <<: *pds
    # The REST API and the dashboard (/ui/). It answers 503 on the routes that need a
    # controller until one is reached. Health: the image's probe, GET /healthz.
    command:
      - api
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --db
      - /data/api.sqlite3
      - --connect
      - tcp/router:7447
      - --zenoh-credentials
      - /run/secrets/operator.json
      - --meshcat-url
      - http://${PDS_PUBLIC_HOST:-127.0.0.1}:${PDS_VIZ_PORT:-7000}/static/
    environment:
      # Passed through from the host's environment when set (never written in this file).
      - PDS_API_TOKEN
    secrets:
      - source: operator
        target: operator.json
    volumes:
      - data:/data
    ports:
      - "${PDS_BIND:-127.0.0.1}:${PDS_API_PORT:-8000}:8000"
    depends_on:
      - router

  viz:
    <<: *pds
    # The meshcat view of every robot on the network. Health: the image's probe, its page.
    command:
      - viz
      - --host
      - 0.0.0.0
      - --port
      - "7000"
      - --connect
      - tcp/router:7447
      - --robot-model
      - ${PDS_ROBOT_MODEL:-iiwa14}
      - --zenoh-credentials
      - /run/secrets/observer.json
    secrets:
      - source: observer
        target: observer.json
    ports:
      - "${PDS_BIND:-127.0.0.1}:${PDS_VIZ_PORT:-7000}:7000"
    depends_on:
      - router

  perturb:
    <<: *pds
    # An example client: once the controller is healthy, it opens a perturbation session on
    # the robot, plays the file (a push, then release), prints the session's figures as JSON
    # (docker compose logs perturb) and exits. A one-shot: it is not restarted; run it again
    # with `docker compose run --rm perturb`. It fails after 5 s if it cannot reach the robot.
    command:
      - perturb
      - --robot
      - ${PDS_ROBOT:-arm1}
      - --connect
      - tcp/router:7447
      - --zenoh-credentials
      - /run/secrets/perturber.json
      - ${PDS_PERTURBATION:-examples/perturbations/push_then_release.yaml}
    restart: "no"
    secrets:
      - source: perturber
        target: perturber.json
    depends_on:
      controller:
        condition: service_healthy
    # A client serves nothing to probe.
    healthcheck:
      disable: true

networks:
  pds: {}

volumes:
  # The API's task database (SQLite).
  data: {}
  # Run logs: the controllers' pacing figures, and `pds sim` runs started with
  # `docker compose run --rm controller sim ... --out /runs/NAME`.
  runs: {}

# Files, one per role, that `pds credentials docker/secrets --robot arm1` makes beside this
# file (the controllers' are mounted as volumes, above). Compose mounts them as they are (a bind
# mount keeps their owner and mode 0600): PDS_UID must own them.
secrets:
  dictionary:
    file: ./secrets/dictionary.txt
  router:
    file: ./secrets/router.json
  operator:
    file: ./secrets/operator.json
  observer:
    file: ./secrets/observer.json
  perturber:
    file: ./secrets/perturber.json
