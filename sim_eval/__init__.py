"""dynamem.sim_eval"""
