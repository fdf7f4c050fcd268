"""A fleet transport too heavy for one robot: two stack and carry a 12 kg crate (see the TOML).

Run it with `cobot run examples/heavy_transport`, or `python examples/heavy_transport.py`,
or from code::

    from examples.heavy_transport import run
    result = run()
    print("\n".join(result.fleet.lines()))
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
