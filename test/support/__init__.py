"""Test fixtures (synthetic bags, broken inputs, synthetic DDS traffic); the runtime
packages never import them. Tests import them as ``support.<module>`` (pytest puts
``test/`` on ``sys.path``); processes run ``test/support/traffic.py`` as a script."""
