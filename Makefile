# Thin wrappers over ./dev (which works without make). Pass extra arguments with ARGS=...,
# e.g. `make demo ARGS=--headless` or `make test ARGS="-k gui -x"`.
.PHONY: demo test setup gui

demo:
	./dev demo $(ARGS)

test:
	./dev test $(ARGS)

setup:
	./dev setup

gui:
	./dev gui $(ARGS)
