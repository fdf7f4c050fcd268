"""Four robots on a timed script: crossings, a roll-over, an orbit (see the TOML).

Run it with `cobot run examples/showcase --rerun spawn`, or from code::

    from examples.showcase import run
    result = run(rerun="save:out/showcase.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
