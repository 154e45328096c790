"""dynamem.sim_eval.tasks"""
