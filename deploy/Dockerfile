# The runtime image of the service, built from nothing: no base image is pulled. The build
# context is the root filesystem that deploy/build-image.sh assembles from the workspace's release
# binaries, the shared libraries they load (ldd), SUMO's `sumo` and `netconvert` with libsumo, and
# configs/. Read deploy/build-image.sh for what goes in and why.
FROM scratch
COPY rootfs/ /
# The writable folders (network cache, bench output, checkpoints) belong to the unprivileged user.
COPY --chown=10001:10001 writable/ /
ENV PATH=/usr/local/bin \
    SUMO_HOME=/opt/sumo/sumo \
    LD_LIBRARY_PATH=/opt/sumo/sumo/lib64 \
    RUST_LOG=info
USER 10001:10001
WORKDIR /app
EXPOSE 50051 50061
LABEL org.opencontainers.image.title="dr-marl-traffic" \
      org.opencontainers.image.description="learner, scheduler and actor (with SUMO and libsumo) of the traffic-signal training service"
