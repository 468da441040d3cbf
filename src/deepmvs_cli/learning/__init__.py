"""The networks (DeepMVS, lite/lite2, residual), their weights, training configs, data sources and the
training run.
"""
