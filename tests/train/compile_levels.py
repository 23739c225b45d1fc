"""XLA CPU optimisation level for the few test programs that execute for long.

The suite compiles at level 0 (``tests/conftest.py``): most of its programs run for seconds, and level
0 compiles them fastest. The off-policy end-to-end worlds and the JaxMARL learning check execute for
tens of seconds to minutes, several times slower at level 0 (test_env's main rollout: 15 s against
3.4 s at level 3); level 1 compiles faster than the default level 3 and ran as fast (3.5 s).
Measured on the AMD EPYC 2-core VM (2026-12-22), each alone with a cold cache: the two off-policy
worlds took 340 s at level 1 against 391 s at level 3 with bit-identical results (every return,
margin and ``at_bound`` fraction equal); test_jaxmarl.py took 52 s against 68 s at level 0 (the whole
file at level 1 through ``XLA_FLAGS``; it now sets the level on its three long programs only);
test_training's tiny ``train_run``, compile-bound, took 125 s at level 1 against 93 s at level 0, so
it stays at 0.

The suite compiles with XLA's older CPU loop emitters (``tests/conftest.py``); these programs switch
the default fusion emitters back on, which keeps the end-to-end worlds' numbers those that their
margins were measured with (every return equal to the run without the suite's flag), and ran them
about as fast (both worlds, alone, cold cache, 2026-12-25: 174 s with the emitters on, 169-174 s
without the suite's flag at all, 185 s with the older emitters).
"""

EXECUTION_BOUND = {"xla_backend_optimization_level": 1, "xla_cpu_use_fusion_emitters": True}
