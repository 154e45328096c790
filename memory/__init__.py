"""dynamem.memory"""
