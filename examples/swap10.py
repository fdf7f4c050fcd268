"""Ten robots swap places across the module, keeping their safety distance (see the TOML).

Run it with `cobot run examples/swap10`, or `python examples/swap10.py`, or from code::

    from examples.swap10 import run
    result = run(rerun="save:out/swap10.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
