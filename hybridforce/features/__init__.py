"""hybridforce.features"""
