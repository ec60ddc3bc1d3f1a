"""hybridforce.study"""
