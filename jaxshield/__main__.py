"""``python -m jaxshield`` and the ``jaxshield`` console script: :func:`jaxshield.cli.main`
run as a program (:func:`jaxshield.interrupts.run_program`), the command line and JAX
loaded inside :func:`jaxshield.interrupts.loading`, so that a Ctrl-C in the seconds they
take is one line too.

    python -m jaxshield train --depth 4 --steps 2000 --out run.npz
"""

from jaxshield.interrupts import loading, run_program


def entry() -> None:
    """The ``jaxshield`` command."""
    with loading("jaxshield"):
        from jaxshield.cli import main
    run_program(main, prog="jaxshield")


if __name__ == "__main__":
    entry()
