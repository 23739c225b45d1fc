"""Adapters that put other projects' environments behind the interface our loop and learners use.

:mod:`.jaxmarl`: JaxMARL's ``MultiAgentEnv`` (MPE ``simple_spread`` for the peer check of issue #4).
"""
