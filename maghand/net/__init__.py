"""The networks: preprocessing, Keras layers and models, training (paper protocol and generalist), export, loading, evaluation."""
