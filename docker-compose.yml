# The services as separate containers around a Zenoh router (DESIGN.md): they
# share nothing but the bus. Each skyfuse process is a Zenoh client of zenohd.
#
#   docker compose up -d                    # router, services, two simulated vehicles and their agents
#   docker compose run --rm submit          # submit the Motala goal and follow it to the end
#   docker compose run --rm robot           # a ground robot: every map version into ./out/robot
#
# The vehicles are `skyfuse sitl` at the fleet's starts (examples/motala/fleet.yaml),
# one home altitude for both: the simulated world's ground is there.
x-skyfuse: &skyfuse
  build: .
  depends_on: [zenohd]
  stop_signal: SIGTERM

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["7447:7447"]

  operator:
    <<: *skyfuse
    command: ["skyfuse", "serve", "operator", "--store", "/data/missions.db", "-m", "client", "-e", "tcp/zenohd:7447"]
    volumes: ["./out/operator:/data"]

  delegation:
    <<: *skyfuse
    command: ["skyfuse", "serve", "delegation", "-m", "client", "-e", "tcp/zenohd:7447"]

  registration:
    <<: *skyfuse
    command: ["skyfuse", "serve", "registration", "-m", "client", "-e", "tcp/zenohd:7447"]

  maps:
    <<: *skyfuse
    command: ["skyfuse", "serve", "maps", "-m", "client", "-e", "tcp/zenohd:7447"]

  sitl-rmax0:
    <<: *skyfuse
    depends_on: []
    command: ["skyfuse", "sitl", "--mavlink", "udpout:agent-rmax0:14550", "--speedup", "10",
              "--home", "58.5295,14.9990,100"]

  agent-rmax0:
    <<: *skyfuse
    command: ["skyfuse", "agent", "--fleet", "examples/motala/fleet.yaml", "--id", "rmax0",
              "--mavlink", "udpin:0.0.0.0:14550", "-m", "client", "-e", "tcp/zenohd:7447"]

  sitl-fw0:
    <<: *skyfuse
    depends_on: []
    command: ["skyfuse", "sitl", "--mavlink", "udpout:agent-fw0:14550", "--speedup", "10", "--platform", "techpod",
              "--home", "58.5395,15.0250,100", "--sysid", "2"]

  agent-fw0:
    <<: *skyfuse
    command: ["skyfuse", "agent", "--fleet", "examples/motala/fleet.yaml", "--id", "fw0",
              "--mavlink", "udpin:0.0.0.0:14550", "-m", "client", "-e", "tcp/zenohd:7447"]

  submit:
    <<: *skyfuse
    profiles: [clients]
    command: ["skyfuse", "submit", "examples/motala/goal.json", "--wait", "--timeout", "1800",
              "-m", "client", "-e", "tcp/zenohd:7447"]

  robot:
    <<: *skyfuse
    profiles: [clients]
    command: ["sh", "-c", "exec skyfuse map follow \"$$MISSION\" --out /robot -m client -e tcp/zenohd:7447"]
    environment: ["MISSION"]
    volumes: ["./out/robot:/robot"]
