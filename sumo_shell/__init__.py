"""The thin SUMO shell: network import, scenarios, the libsumo session.

Everything that talks to SUMO lives here; decisions live in ``mtjax``.
"""
