"""From videos to keypoints: a pose estimator whose model files ship inside its own package
(MediaPipe Holistic), run offline on each camera's video in an environment of its own
(``drakehand.detect.environment``), its landmarks written as the package's keypoint files
(``drakehand.detect.videos``)."""
