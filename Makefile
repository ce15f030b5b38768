# The two commands of the README. Both bootstrap what they need (idempotent).
.PHONY: demo test bootstrap bench lint bundle

bootstrap:
	@bash scripts/bootstrap.sh

## Generate the default dataset (embedded defaults, no input files) into out/demo.
demo: bootstrap
	cargo build --release --bin depthgen
	./target/release/depthgen gen --out out/demo
	@echo
	@echo "Dataset: out/demo (manifest.json + seq-*.mcap)."
	@echo "View:    open out/demo/seq-00000.mcap in Foxglove (app.foxglove.dev > Open local file);"
	@echo "         Image panel on /camera/image, Plot on /drone/state.v[0], /labels.d_m; 3D panel on /tf."
	@echo "World:   ./target/release/depthgen world --seed 0 --with-drone --out out/world.xml"

## Run the whole test suite. No incremental caches: a clean build's test binaries already take
## several GB, and the caches would double the workspace crates' share for no gain on one run.
test: bootstrap
	CARGO_INCREMENTAL=0 cargo test --workspace

## cfmpc for the Jetson (aarch64, glibc 2.31), checked under qemu; RUN=<run> also writes a bundle.
bundle: bootstrap
	bash scripts/bundle.sh

bench: bootstrap
	cargo build --release --bin depthgen
	./target/release/depthgen gen --bench

lint:
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets -- -D warnings
