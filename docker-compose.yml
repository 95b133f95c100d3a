# The system as separate containers around a Zenoh router (DESIGN.md): they share nothing but the bus.
# Every skyfuse process is a Zenoh client of zenohd (-m client -e tcp/zenohd:7447), and each vehicle's
# MAVLink link goes to its own agent only.
#
#   docker compose up -d                     # router, services, three simulated vehicles and their agents
#   docker compose run --rm submit           # submit the Motala goal and follow it to the end
#   mkdir -p out/robot && MISSION=MID docker compose run --rm robot   # every map version into ./out/robot
#
# The router (deploy/zenohd.json5) keeps the latest map of each mission in a memory storage, so
# `skyfuse map get` is answered while the maps service restarts. The mission store is the volume
# `missions` (the operator's), the maps the volume `maps` (the maps service's own store: its version files
# and numbering survive a restart); no other container mounts either.
#
# The vehicles are `skyfuse sitl` at the starts of examples/motala/fleet-radar.yaml, one home altitude for
# all: the simulated world's ground is there. Each process reads the settings `skyfuse demo` flies with
# (examples/motala/demo/): sitl-<agent>.yaml the vehicle's GNSS bias (RTK-grade for the LiDAR helicopter,
# 1–3 m for the camera and radar vehicles), agent-<sensor>.yaml the agent's, registration.yaml and maps.yaml
# the services'.
x-skyfuse: &skyfuse
  build: .
  image: skyfuse:0.1.0
  depends_on: [zenohd]
  stop_signal: SIGTERM
  restart: on-failure

services:
  zenohd:
    image: eclipse/zenoh:1.10.2 # the eclipse-zenoh Python package's version
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes: ["./deploy/zenohd.json5:/etc/zenoh/zenohd.json5:ro"]
    ports: ["7447:7447"]
    restart: on-failure

  operator:
    <<: *skyfuse
    command: ["skyfuse", "serve", "operator", "--store", "/data/missions/missions.db",
              "-m", "client", "-e", "tcp/zenohd:7447"]
    volumes: ["missions:/data/missions"]

  delegation:
    <<: *skyfuse
    command: ["skyfuse", "serve", "delegation", "-m", "client", "-e", "tcp/zenohd:7447"]

  registration:
    <<: *skyfuse
    command: ["skyfuse", "serve", "registration", "--registration-config", "examples/motala/demo/registration.yaml",
              "-m", "client", "-e", "tcp/zenohd:7447"]

  maps:
    <<: *skyfuse
    command: ["skyfuse", "serve", "maps", "--store", "/data/maps/maps.db",
              "--maps-config", "examples/motala/demo/maps.yaml", "-m", "client", "-e", "tcp/zenohd:7447"]
    volumes: ["maps:/data/maps"]

  sitl-rmax0:
    <<: *skyfuse
    depends_on: [agent-rmax0] # its agent's name resolves once that container runs
    command: ["skyfuse", "sitl", "--mavlink", "udpout:agent-rmax0:14550", "--speedup", "10",
              "--platform", "rmax", "--sysid", "1", "--home", "58.5295,14.9990,100",
              "-c", "examples/motala/demo/sitl-rmax0.yaml"]

  agent-rmax0:
    <<: *skyfuse
    command: ["skyfuse", "agent", "--fleet", "examples/motala/fleet-radar.yaml", "--id", "rmax0",
              "-c", "examples/motala/demo/agent-lidar.yaml", "--mavlink", "udpin:0.0.0.0:14550",
              "--heartbeat-timeout", "60", "-m", "client", "-e", "tcp/zenohd:7447"]

  sitl-fw0:
    <<: *skyfuse
    depends_on: [agent-fw0]
    command: ["skyfuse", "sitl", "--mavlink", "udpout:agent-fw0:14550", "--speedup", "10",
              "--platform", "techpod", "--sysid", "2", "--home", "58.5395,15.0250,100",
              "-c", "examples/motala/demo/sitl-fw0.yaml"]

  agent-fw0:
    <<: *skyfuse
    command: ["skyfuse", "agent", "--fleet", "examples/motala/fleet-radar.yaml", "--id", "fw0",
              "-c", "examples/motala/demo/agent-camera.yaml", "--mavlink", "udpin:0.0.0.0:14550",
              "--heartbeat-timeout", "60", "-m", "client", "-e", "tcp/zenohd:7447"]

  sitl-radar0:
    <<: *skyfuse
    depends_on: [agent-radar0]
    command: ["skyfuse", "sitl", "--mavlink", "udpout:agent-radar0:14550", "--speedup", "10",
              "--platform", "quad", "--sysid", "3", "--home", "58.5290,15.0080,100",
              "-c", "examples/motala/demo/sitl-radar0.yaml"]

  agent-radar0:
    <<: *skyfuse
    command: ["skyfuse", "agent", "--fleet", "examples/motala/fleet-radar.yaml", "--id", "radar0",
              "-c", "examples/motala/demo/agent-radar.yaml", "--mavlink", "udpin:0.0.0.0:14550",
              "--heartbeat-timeout", "60", "-m", "client", "-e", "tcp/zenohd:7447"]

  submit:
    <<: *skyfuse
    profiles: [clients]
    restart: "no"
    command: ["skyfuse", "submit", "examples/motala/goal.json", "--wait", "--timeout", "1800",
              "-m", "client", "-e", "tcp/zenohd:7447"]

  robot:
    <<: *skyfuse
    profiles: [clients]
    restart: "no"
    command: ["sh", "-c", "exec skyfuse map follow \"$$MISSION\" --out /robot -m client -e tcp/zenohd:7447"]
    environment: ["MISSION"]
    volumes: ["./out/robot:/robot"]

volumes:
  missions:
  maps:
