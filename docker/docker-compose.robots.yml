# More robots: a controller per robot, each with an id of its own, beside docker-compose.yml's
# arm1. Start all of them with
#
#     docker compose -f docker-compose.yml -f docker-compose.robots.yml up -d
#
# The API, the dashboard and the visualiser need no change: they connect to the router and
# find every robot by its liveliness token.
#
# Why not `docker compose up --scale controller=N`: the replicas of one service share one
# command, so they would all claim the same robot id (and one robot's state would come from N
# loops). A robot's id is its name in every key, event and stored task; it has to be given.
#
# Each robot's controller joins with credentials of its own, which speak for that robot only:
# make them with the others, `pds credentials docker/secrets --robot arm1 --robot arm2 --robot
# arm3` (or add them to an existing set: `pds credentials docker/secrets --robot arm2 --robot
# arm3`, then restart the router, which reads the dictionary when it starts).
#
# To add robot N: copy a block, and change the id in its five places (the service's name,
# --robot, --timing-out, the healthcheck's --robot and the credentials file). tests/docker checks
# that they agree and that no two controllers share an id. Each controller runs a 1 kHz loop:
# budget a core for each (two robots and the rest of the deployment already share a 2-core
# machine tightly).
#
# Every block extends docker-compose.yml's controller (image, secrets, volumes, restart, init,
# user) and replaces what names the robot; its credentials file replaces arm1's, mounted at the
# same path.

services:
  controller-arm2:
    extends: {file: docker-compose.yml, service: controller}
    command: [controller, --robot, arm2, --robot-model, "${PDS_ROBOT_MODEL:-iiwa14}",
              --task, "${PDS_TASK:-examples/tasks/linear_conservative.yaml}",
              --connect, tcp/router:7447, --zenoh-credentials, /run/secrets/controller.json,
              --timing-out, /runs/arm2-timing.json]
    volumes:
      - {type: bind, source: ./secrets/controller-arm2.json,
         target: /run/secrets/controller.json, read_only: true}
    healthcheck:
      test: [CMD, pds, state, --robot, arm2, --connect, tcp/router:7447, --count, "1",
             --zenoh-credentials, /run/secrets/observer.json]

  controller-arm3:
    extends: {file: docker-compose.yml, service: controller}
    command: [controller, --robot, arm3, --robot-model, "${PDS_ROBOT_MODEL:-iiwa14}",
              --task, "${PDS_TASK:-examples/tasks/linear_conservative.yaml}",
              --connect, tcp/router:7447, --zenoh-credentials, /run/secrets/controller.json,
              --timing-out, /runs/arm3-timing.json]
    volumes:
      - {type: bind, source: ./secrets/controller-arm3.json,
         target: /run/secrets/controller.json, read_only: true}
    healthcheck:
      test: [CMD, pds, state, --robot, arm3, --connect, tcp/router:7447, --count, "1",
             --zenoh-credentials, /run/secrets/observer.json]
