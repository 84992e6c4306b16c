# Both targets create .venv in the checkout and install the project into it on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint clean deploy-check image

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/demewalk run --demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The deployments run for real (deploy/README.md): the image, a compose cluster (Compose v1 and v2),
# a Slurm job, the Kubernetes schemas, the systemd units (systemd-analyze, and run in a container).
# Needs root, Docker, Slurm, debootstrap (.ci/run installs them); kept out of `make test`. IMAGE_OPTS: deploy/build-image.sh's (--base python:3.11-slim
# where a registry can be reached).
IMAGE_OPTS ?= --local-base
image: $(STAMP)
	deploy/start-dockerd.sh
	deploy/build-image.sh $(IMAGE_OPTS)

deploy-check: image
	deploy/get-compose-v2.sh
	$(BIN)/python -c 'import kubernetes_validate' 2>/dev/null || $(BIN)/pip install --quiet 'kubernetes-validate>=1.35,<2'
	$(BIN)/python -m pytest -q -s -rs -p no:cacheprovider deploy/checks

lint: $(STAMP)
	$(BIN)/ruff check .

# Never runs/ as a whole: it holds the committed run archives (runs/*.dwa) and every local run
# database beside them. Only the demo's pictures, which `make run` draws again, go.
clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache runs/demo-fig6.png runs/demo-report
