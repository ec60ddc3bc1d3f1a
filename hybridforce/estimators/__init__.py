"""hybridforce.estimators"""
