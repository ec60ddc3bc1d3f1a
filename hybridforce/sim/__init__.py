"""hybridforce.sim"""
