"""Model building: the teacher's demonstrations, the base controller's recipe and card, the context encoder."""
