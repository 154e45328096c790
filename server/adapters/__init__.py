"""dynamem.server.adapters"""
