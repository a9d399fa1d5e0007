#!/bin/sh
# Install YADE 2023.02a from Debian's own package (bookworm: `apt-cache policy yade` gives
# 2023.02a-1). It pulls ~240 packages (Qt, VTK, OpenMPI, ...); run it once, as root, with nice.
# Installs the `yade` command (also yade-batch and the yade-longdouble / -float128 / -mpfr150
# variants); the harness uses plain `yade` (double precision, like warpfiber).
set -e
apt-cache policy yade
apt-get update
DEBIAN_FRONTEND=noninteractive apt-get install -y yade
yade --version 2>/dev/null || true
dpkg -l yade | tail -n 1
