"""hybridforce.stream"""
