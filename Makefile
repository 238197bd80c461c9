# The two commands of the README. Both install what is missing first (scripts/deps.sh).
.PHONY: deps demo test lint bench

# Runs detect on the bundled real sample (central Athens, 1 m LiDAR) into out/.
demo: deps
	mkdir -p out
	cargo run --release -- detect \
	    --dsm tests/data/umep_athens/DSM.tif --dtm tests/data/umep_athens/DEM.tif \
	    --out out/athens-zones.tif --preview out/athens-zones.png --summary out/athens-zones.json
	/usr/bin/python3 -m osgeo_utils.samples.validate_cloud_optimized_geotiff out/athens-zones.tif

# Every test: unit, property (seam exactness), gdaldem comparison, end to end.
test: deps
	cargo test --all-targets

lint: deps
	cargo fmt --all -- --check
	cargo clippy --all-targets -- -D warnings

deps:
	@scripts/deps.sh
