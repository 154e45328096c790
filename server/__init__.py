"""dynamem.server"""
