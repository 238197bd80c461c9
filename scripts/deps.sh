#!/usr/bin/env bash
# Installs what landing-sites needs to build and test, only when it is missing:
# GDAL's headers and library (libgdal-dev), its command-line tools (gdal-bin: gdaldem,
# gdalbuildvrt, gdal_translate, used by the tests and the benchmark), Debian's Python GDAL
# bindings (python3-gdal: the COG validator and gdal_calc.py), pkg-config, Slurm with munge
# for the cluster tests, PostgreSQL 15 with PostGIS 3 for the serving tests, and strace (its
# fault injection kills runs at chosen system calls in tests/nightly.rs).
set -euo pipefail

missing=()
command -v pkg-config >/dev/null || missing+=(pkg-config)
pkg-config --exists gdal 2>/dev/null || missing+=(libgdal-dev)
command -v gdaldem >/dev/null && command -v gdal_translate >/dev/null || missing+=(gdal-bin)
/usr/bin/python3 -c 'import osgeo_utils.samples.validate_cloud_optimized_geotiff' 2>/dev/null || missing+=(python3-gdal)
# The cluster tests start a real single-node Slurm on loopback (tests/slurm/start.sh).
command -v slurmctld >/dev/null || missing+=(slurmctld)
command -v slurmd >/dev/null || missing+=(slurmd)
command -v sbatch >/dev/null || missing+=(slurm-client)
command -v munged >/dev/null || missing+=(munge)
# The serving tests start a real PostgreSQL with PostGIS in a temporary folder (tests/pg/start.sh).
[ -x /usr/lib/postgresql/15/bin/initdb ] || missing+=(postgresql-15)
[ -f /usr/share/postgresql/15/extension/postgis.control ] || missing+=(postgresql-15-postgis-3)
command -v strace >/dev/null || missing+=(strace)
command -v cargo >/dev/null || { echo "cargo is missing: install Rust (https://rustup.rs) first" >&2; exit 1; }

if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}" >&2
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}"
fi
