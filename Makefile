# The README's two commands: `make demo` and `make test`. Each installs what is missing first.
VENV ?= .venv
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

$(STAMP): pyproject.toml scripts/install.sh
	VENV=$(VENV) bash scripts/install.sh

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cslpose demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
