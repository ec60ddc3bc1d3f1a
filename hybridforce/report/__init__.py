"""hybridforce.report"""
