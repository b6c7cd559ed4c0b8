"""Simulation: LIBERO (lada.sim.libero), the MimicGen family (lada.sim.mimicgen), scripted
experts and the parallel, resumable evaluator. Simulators are imported lazily."""
