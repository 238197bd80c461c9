# The two commands of the README. Both install what is missing first (scripts/deps.sh).
.PHONY: deps demo test lint bench

# Runs detect on the bundled real sample (central Athens, 1 m LiDAR) into out/.
demo: deps
	mkdir -p out
	cargo run --release -- detect \
	    --dsm tests/data/umep_athens/DSM.tif --dtm tests/data/umep_athens/DEM.tif \
	    --out out/athens-zones.tif --preview out/athens-zones.png --summary out/athens-zones.json
	/usr/bin/python3 -m osgeo_utils.samples.validate_cloud_optimized_geotiff out/athens-zones.tif

# Every test: the GDAL-free core alone (no GDAL in its dependency tree), then unit, property
# (seam exactness), gdaldem comparison and end to end.
test: deps
	cargo test --lib --no-default-features
	cargo test --all-targets

# Formatting, clippy (with and without GDAL), and the structure rules: no function in src/
# over 120 lines, at most 27 unsafe sites, each with a SAFETY comment.
lint: deps
	cargo fmt --all -- --check
	cargo clippy --all-targets -- -D warnings
	cargo clippy --lib --no-default-features -- -D warnings
	@! cargo tree --no-default-features -e normal | grep -i gdal || { echo "the core depends on GDAL"; exit 1; }
	/usr/bin/python3 scripts/fn-lengths.py 120
	/usr/bin/python3 scripts/unsafe-sites.py 27 > /dev/null

deps:
	@scripts/deps.sh
