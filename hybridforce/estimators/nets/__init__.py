"""The founding paper's CNNs (Gessert et al., IJCARS 2018) in PyTorch.

``CNNForceEstimator(architecture=...)`` is a scikit-learn regressor on pairs of volumes
``X`` of shape ``(n, 2, Z, Y, X)``; ``ARCHITECTURES`` names the five variants::

    from hybridforce.estimators.nets import CNNForceEstimator
    cnn = CNNForceEstimator("siamcnn", width=16).fit(X_train, y_train, X_val, y_val)
    forces = cnn.predict(X_test)          # (n, 3) newtons

torch is imported here and nowhere else in hybridforce.
"""

from hybridforce.estimators.nets.architectures import ARCHITECTURES, Architecture
from hybridforce.estimators.nets.estimator import CNNForceEstimator
from hybridforce.estimators.nets.network import ForceResNet, count_parameters

__all__ = ["CNNForceEstimator", "ARCHITECTURES", "Architecture", "ForceResNet",
           "count_parameters"]
