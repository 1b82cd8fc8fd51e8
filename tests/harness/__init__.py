"""Test machinery (the one place for it; conftest.py keeps only fixtures): the importer-side FMU wrapper and
loop (slave), FMU sets (fixtures), child-process environment (child), state transfer, C loop harness, tiny MLP.

The FMU fuzzer, state corruption and libcosim runner are library tools: ``optislip.cosim.fuzz``,
``optislip.cosim.state_corruption``, ``optislip.cosim.libcosim``.
"""
