# Access control for docker-compose.yml (docs/DEPLOYMENT.md, "Access control"):
#
#   docker compose -f docker-compose.yml -f deploy/zenoh/compose.acl.yml up
#
# Replace every CHANGE-ME password in deploy/zenoh first (credentials.txt and the file of each user). The router
# then admits only sessions that log in, and lets a robot do only what robots do (router.json5). The servers
# become clients of the router that listen on nothing, so no session can reach them around it. Each container
# gets only its own file. Paths are relative to the project directory (the first file's), as compose reads
# every file. tests/deploy/test_zenoh_acl.py runs these services as subprocesses.
services:
  zenoh:
    command: ["-c", "/etc/clasp-zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/clasp-zenoh/router.json5:ro
      - ./deploy/zenoh/credentials.txt:/etc/clasp-zenoh/credentials.txt:ro

  server: &server
    environment:
      CLASP_ZENOH_MODE: client
      CLASP_ZENOH_LISTEN: ""
      ZENOH_CONFIG: /etc/clasp-zenoh/server.json5
    volumes:
      - ./deploy/zenoh/server.json5:/etc/clasp-zenoh/server.json5:ro

  server-2: *server

  sim:
    environment:
      ZENOH_CONFIG: /etc/clasp-zenoh/robot.json5
    volumes:
      - ./deploy/zenoh/robot.json5:/etc/clasp-zenoh/robot.json5:ro
