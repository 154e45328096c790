"""dynamem.client"""
