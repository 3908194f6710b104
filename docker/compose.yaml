# Two TI sites on one Docker host, one container per service, routers linked router to router.
#   docker compose -f docker/compose.yaml up --build        # Ctrl-C (or `down`) stops everything
# Recordings land in the `recordings` volume: site-A-watching-B.rrd and site-B-watching-A.rrd.
# For two real machines run only one site's services per machine (see README, "Two machines"):
#   machine A: docker compose -f docker/compose.yaml up certs captures router-a replay-a encoder-a decoder-a
#   machine B: SKELCOMP_SITE_A_ROUTER=tls/<machine A>:7447 docker compose -f docker/compose.yaml \
#                up certs captures router-b replay-b encoder-b decoder-b
#
# Security: a one-shot `certs` service makes a CA and both sites' certificates in the `certs`
# volume (once); the routers mount it read-only and link over mTLS (tls/ on port 7447, the only
# port a router publishes). A site's replay, encoder and decoder share its router's network
# namespace (network_mode: service:router-x) and dial it on 127.0.0.1:7446, which nothing outside
# the site can reach. On two machines each gets only ca.pem and its own site's .pem and .key
# (see docs/deployment.md); the CA key stays with whoever runs the federation.
#
# Shared memory: each Zenoh session makes a 16 MiB pool in /dev/shm, the replay one of 8 time steps
# of raw frames (118 MiB for the default rig, --shm-pool-mb), and raw frames (about 230 MB/s per
# site) travel through it. Docker's default /dev/shm is 64 MB, so every site's router owns a larger
# one (shm_size) that the site's other containers join (ipc: service:router-x); Zenoh then uses
# shared memory between them and plain TCP across sites.

x-skelcomp: &skelcomp
  image: skelcomp:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  stop_signal: SIGTERM
  stop_grace_period: 15s
  volumes:
    - captures:/data/captures
    - recordings:/data/recordings

x-site-a: &site-a
  <<: *skelcomp
  ipc: "service:router-a"
  network_mode: "service:router-a"
  restart: on-failure
  depends_on:
    captures:
      condition: service_completed_successfully
    router-a:
      condition: service_started

x-site-b: &site-b
  <<: *skelcomp
  ipc: "service:router-b"
  network_mode: "service:router-b"
  restart: on-failure
  depends_on:
    captures:
      condition: service_completed_successfully
    router-b:
      condition: service_started

services:
  # One-shot: synthesize the two built-in captures into the volume (about a minute each, once).
  captures:
    <<: *skelcomp
    command: ["captures", "--data", "/data/captures", "default-a", "default-b"]
    restart: "no"

  # One-shot: the federation's CA and both sites' keys and certificates (kept on later runs).
  certs:
    <<: *skelcomp
    command: ["certs", "federation", "--dir", "/certs", "--if-missing", "A=router-a,127.0.0.1", "B=router-b,127.0.0.1"]
    volumes:
      - certs:/certs
    restart: "no"

  router-a:
    <<: *skelcomp
    command:
      - router
      - --listen
      - tls/0.0.0.0:7447
      - --listen
      - tcp/127.0.0.1:7446
      - --site
      - A
      - --peer
      - B
      - --certs
      - /certs
    volumes:
      - certs:/certs:ro
    depends_on:
      certs:
        condition: service_completed_successfully
    ipc: shareable
    shm_size: "1gb"
    ports:
      - "7447:7447"
    restart: unless-stopped

  router-b:
    <<: *skelcomp
    command:
      - router
      - --listen
      - tls/0.0.0.0:7447
      - --listen
      - tcp/127.0.0.1:7446
      - --connect
      - ${SKELCOMP_SITE_A_ROUTER:-tls/router-a:7447}  # machine A's router when the sites are apart
      - --site
      - B
      - --peer
      - A
      - --certs
      - /certs
    volumes:
      - certs:/certs:ro
    depends_on:
      certs:
        condition: service_completed_successfully
    ipc: shareable
    shm_size: "1gb"
    ports:
      - "7448:7447"
    restart: unless-stopped

  replay-a:
    <<: *site-a
    command: ["replay", "/data/captures/default-a", "--site", "A", "--connect", "tcp/127.0.0.1:7446", "--loop"]

  encoder-a:
    <<: *site-a
    command: ["encoder", "--site", "A", "--connect", "tcp/127.0.0.1:7446"]

  decoder-a:
    <<: *site-a
    command:
      - decoder
      - --watch
      - B
      - --site
      - A
      - --connect
      - tcp/127.0.0.1:7446
      - --rerun
      - save:/data/recordings/site-A-watching-B.rrd

  replay-b:
    <<: *site-b
    command: ["replay", "/data/captures/default-b", "--site", "B", "--connect", "tcp/127.0.0.1:7446", "--loop"]

  encoder-b:
    <<: *site-b
    command: ["encoder", "--site", "B", "--connect", "tcp/127.0.0.1:7446"]

  decoder-b:
    <<: *site-b
    command:
      - decoder
      - --watch
      - A
      - --site
      - B
      - --connect
      - tcp/127.0.0.1:7446
      - --rerun
      - save:/data/recordings/site-B-watching-A.rrd

volumes:
  captures:
  recordings:
  certs:
